"""Provenance manifest of a session folder: what produced these files, from what, with which seeds.

Written at session start and rewritten at the end (with the clock offsets seen), atomically, so a
crash never leaves a half-written manifest. Hosts are the link endpoints and a label for the
machine: a digest of its host name (the same PC gets the same label, and a host name that names a
person never reaches the record), or the device name set in COMANIP_HOST_NAME, or the host name if
the study file says `privacy.host_name: record`; never user accounts.
"""

from __future__ import annotations

import hashlib
import os
import platform
import socket
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from experiment_server.sessions import write_json_atomic

MANIFEST_NAME = "manifest.json"


def machine_label(host_name: str = "label") -> str:
    """This machine in a record: COMANIP_HOST_NAME if the lab set one, else `host-` + 10 hex digits of
    the SHA-256 of the host name (stable per machine, not reversible to a name like "janes-laptop");
    the host name itself only if the study file asks for it (`privacy.host_name: record`)."""
    chosen = os.environ.get("COMANIP_HOST_NAME", "").strip()
    if chosen:
        return chosen[:64]
    if host_name == "record":
        return socket.gethostname()[:64]
    return "host-" + hashlib.sha256(socket.gethostname().encode("utf-8")).hexdigest()[:10]


def _git_commit(repo: Path) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def build_manifest(*, session_id: str, participant_id: str, study_path: Path, seeds: dict[str, Any],
                   hosts: dict[str, str], clock_offsets: dict[str, dict[str, int]] | None = None,
                   extra: dict[str, Any] | None = None, commit: str | None = None) -> dict[str, Any]:
    """The manifest; `commit` is the software's git commit if already known (else git is asked)."""
    try:
        version = metadata.version("comanip")
    except metadata.PackageNotFoundError:
        version = "unknown"
    repo = Path(__file__).resolve().parents[2]
    return {
        "format": "comanip-session/1",
        "session_id": session_id,
        "participant_id": participant_id,
        "software": {"name": "comanip", "version": version, "commit": commit or _git_commit(repo),
                     "python": sys.version.split()[0], "platform": platform.platform()},
        "study": {"file": Path(study_path).name, "sha256": file_sha256(study_path)},
        "seeds": seeds,
        "hosts": hosts,
        "clock_offsets": clock_offsets or {},
        "written_at_unix_ns": time.time_ns(),
        **(extra or {}),
    }


def write_manifest(folder: Path, manifest: dict[str, Any]) -> Path:
    path = Path(folder) / MANIFEST_NAME
    write_json_atomic(path, manifest)
    return path
