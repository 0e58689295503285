"""`comanip gateway --realtime`: ask the kernel for a real-time loop, and say what was granted.

Two requests, each of which may be refused without stopping the gateway (the loop's own
deadline pacing still holds; docs/gateway.md):

* ``SCHED_FIFO`` at ``priority`` for the process (``os.sched_setscheduler``; needs CAP_SYS_NICE
  or an RLIMIT_RTPRIO, else EPERM): the loop's wake-ups then pre-empt every ordinary process on
  its core instead of waiting for the fair scheduler.
* ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through libc (needs CAP_IPC_LOCK or a large enough
  RLIMIT_MEMLOCK): no page of the gateway is paged out and faulted back in mid-tick.

This is the pattern ros2_control's realtime_tools use for their real-time thread.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
from dataclasses import dataclass

__all__ = ["DEFAULT_PRIORITY", "RealtimeResult", "request_realtime"]

DEFAULT_PRIORITY = 80  # below the kernel's own threaded IRQ handlers (50..99 are common; 99 is watchdog)
_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RealtimeResult:
    fifo: bool
    mlock: bool
    notes: tuple[str, ...]

    def line(self) -> str:
        """One line for the console: what was asked, what was granted."""
        got = [f"SCHED_FIFO {'granted' if self.fifo else 'refused'}", f"mlockall {'granted' if self.mlock else 'refused'}"]
        return "realtime: " + ", ".join(got) + (f" ({'; '.join(self.notes)})" if self.notes else "")


def request_realtime(priority: int = DEFAULT_PRIORITY) -> RealtimeResult:
    notes: list[str] = []
    fifo = False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
    except PermissionError:
        notes.append("SCHED_FIFO: EPERM, needs CAP_SYS_NICE or an rtprio limit (see docs/gateway.md)")
    except (OSError, AttributeError) as exc:
        notes.append(f"SCHED_FIFO: {exc}")
    mlock = False
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        notes.append("mlockall: libc not found")
    else:
        libc = ctypes.CDLL(libc_name, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            mlock = True
        else:
            err = ctypes.get_errno()
            hint = ", needs CAP_IPC_LOCK or a larger memlock limit" if err in (errno.EPERM, errno.ENOMEM) else ""
            notes.append(f"mlockall: {errno.errorcode.get(err, err)}{hint}")
    return RealtimeResult(fifo, mlock, tuple(notes))
