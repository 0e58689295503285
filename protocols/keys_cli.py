"""`comanip keys NAME [--dir DIR]`: write a CURVE key pair for a server or a headset."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocols.keys import KeyFileError, create_keypair


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", help="device name: 'server' for the experiment server, e.g. 'headset-1' for a headset")
    parser.add_argument("--dir", type=Path, default=Path("keys"),
                        help="directory to write NAME.key and NAME.key_secret into (default ./keys); "
                             "headset keys go in the server's allow-list, e.g. keys/clients")
    parser.add_argument("--force", action="store_true", help="replace an existing key pair of that name")


def run(args: argparse.Namespace) -> int:
    try:
        pair = create_keypair(args.dir, args.name, force=args.force)
    except KeyFileError as exc:
        print(f"comanip keys: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"comanip keys: cannot write to {args.dir}: {exc.strerror}", file=sys.stderr)
        return 2
    print(f"public key  {pair.public_file}  (copy freely)")
    print(f"secret key  {pair.secret_file}  (mode 0600, keep on this device)")
    print(f"public key (Z85): {pair.public_z85}")
    return 0
