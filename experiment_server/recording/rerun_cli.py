"""The `rerun` command-line tool shipped inside rerun-sdk, with its usage analytics off.

The viewer collects anonymous usage data unless told not to; comanip tells it not to
before it ever starts a viewer or CLI, unless COMANIP_RERUN_ANALYTICS=1 is set.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path


def rerun_executable() -> str:
    local = Path(sys.executable).with_name("rerun")
    if local.exists():
        return str(local)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the `rerun` CLI (from rerun-sdk) is not installed")
    return found


def ensure_analytics_disabled() -> None:
    if os.environ.get("COMANIP_RERUN_ANALYTICS") == "1":
        return
    exe = rerun_executable()
    try:
        out = subprocess.run([exe, "analytics", "config"], capture_output=True, text=True, timeout=30)
        enabled = json.loads(out.stdout).get("analytics_enabled", True) if out.returncode == 0 else True
    except (ValueError, OSError, subprocess.SubprocessError):
        enabled = True
    if enabled:
        subprocess.run([exe, "analytics", "disable"], capture_output=True, timeout=30)


def run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run `rerun ARGS...` (analytics off), capturing its output."""
    ensure_analytics_disabled()
    return subprocess.run([rerun_executable(), *args], capture_output=True, text=True, timeout=timeout)
