"""CURVE key-pair files in ZeroMQ's certificate format (`zmq.auth.create_certificates`).

`NAME.key` holds the public key (safe to copy anywhere), `NAME.key_secret` the pair (stays
on the machine that owns it, mode 0600). The layout a lab uses, see docs/protocol.md:

    keys/server.key_secret       the experiment server's pair (never leaves the operator PC)
    keys/server.key              copied to every headset (its `curve_serverkey`)
    keys/clients/headset-1.key   a headset's public key: in this directory = allowed
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import zmq.auth

_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class KeyFileError(ValueError):
    """A key file that is missing, unreadable or lacks the key it should hold."""


@dataclass(frozen=True, slots=True)
class KeyPairFiles:
    public_file: Path
    secret_file: Path
    public_z85: str


def create_keypair(directory: str | Path, name: str, *, force: bool = False) -> KeyPairFiles:
    """Write NAME.key and NAME.key_secret into `directory` (created if needed)."""
    if not _NAME.match(name) or name.startswith("."):
        raise KeyFileError(f"key name {name!r}: use 1-64 of A-Z a-z 0-9 _ . - (a device name, never a person's)")
    d = Path(directory)
    public, secret = d / f"{name}.key", d / f"{name}.key_secret"
    if not force:
        for p in (public, secret):
            if p.exists():
                raise KeyFileError(f"{p} already exists; refusing to overwrite a key (use --force to replace it)")
    d.mkdir(parents=True, exist_ok=True)
    pub_path, sec_path = zmq.auth.create_certificates(str(d), name)
    os.chmod(sec_path, 0o600)
    return KeyPairFiles(Path(pub_path), Path(sec_path), load_public_key(pub_path).decode("ascii"))


def _load(path: str | Path) -> tuple[bytes, bytes | None]:
    p = Path(path)
    if not p.is_file():
        raise KeyFileError(f"key file {p} does not exist (create it with `comanip keys NAME --dir {p.parent}`)")
    try:
        return zmq.auth.load_certificate(p)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"key file {p}: {exc}") from None


def load_public_key(path: str | Path) -> bytes:
    """The Z85 public key of a `.key` (or `.key_secret`) file."""
    return _load(path)[0]


def load_secret_certificate(path: str | Path) -> tuple[bytes, bytes]:
    """(public, secret) Z85 keys of a `.key_secret` file."""
    public, secret = _load(path)
    if not secret:
        raise KeyFileError(f"key file {path} holds no secret key (pass the .key_secret file, not the .key)")
    return public, secret


def allowed_keys(directory: str | Path) -> dict[bytes, str]:
    """Public key -> file stem of every `.key` file in an allow-list directory."""
    d = Path(directory)
    if not d.is_dir():
        raise KeyFileError(f"allow-list directory {d} does not exist")
    return {load_public_key(p): p.stem for p in sorted(d.glob("*.key"))}
