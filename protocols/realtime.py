"""`--realtime` (gateway and server): ask the kernel for real-time scheduling, say what was granted.

Two requests, each of which may be refused without stopping the program (its own deadline pacing
still holds; docs/gateway.md, docs/running-a-study.md):

* ``SCHED_FIFO`` at ``priority`` for the calling thread (``os.sched_setscheduler`` with pid 0 is the
  calling thread on Linux; needs CAP_SYS_NICE or an RLIMIT_RTPRIO, else EPERM): its wake-ups then
  pre-empt every ordinary process on its core instead of waiting for the fair scheduler. With
  ``inherit=False`` the policy carries ``SCHED_RESET_ON_FORK``, so threads and processes it starts
  later stay ordinary: only the thread that asked is real-time (the server's heartbeat thread).
  With ``inherit=True`` they inherit it (`serve` asks so before it starts any, so that no thread
  holding the GIL waits behind ordinary programs).
* ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through libc (needs CAP_IPC_LOCK or a large enough
  RLIMIT_MEMLOCK): no page is paged out and faulted back in mid-tick. Process-wide, optional.

This is the pattern ros2_control's realtime_tools use for their real-time thread. The priorities
order the programs of one PC: the gateway's loop above the server's heartbeat thread above the
server's session loop, all below the kernel's threaded interrupt handlers.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
from dataclasses import dataclass

__all__ = ["DEFAULT_PRIORITY", "SERVER_LINK_PRIORITY", "SERVER_LOOP_PRIORITY", "RealtimeResult", "request_realtime",
           "zmq_io_threads"]

DEFAULT_PRIORITY = 80  # the gateway's loop; below the kernel's threaded IRQ handlers (50..99 common; 99 watchdog)
SERVER_LINK_PRIORITY = 70  # the server's gateway-link I/O thread: the deadman heartbeats
SERVER_LOOP_PRIORITY = 60  # the server's session loop
_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RealtimeResult:
    fifo: bool
    mlock: bool | None  # None: not asked for
    notes: tuple[str, ...]
    who: str = ""
    zmq_io: int | None = None  # ZeroMQ I/O threads made SCHED_FIFO too (None: not asked)

    @property
    def granted(self) -> bool:
        return self.fifo and self.mlock is not False

    def line(self) -> str:
        """One line for the console: what was asked, what was granted."""
        got = [f"SCHED_FIFO {'granted' if self.fifo else 'refused'}"]
        if self.zmq_io is not None:
            got.append(f"{self.zmq_io} ZeroMQ I/O thread(s) with it")
        if self.mlock is not None:
            got.append(f"mlockall {'granted' if self.mlock else 'refused'}")
        who = f" {self.who}" if self.who else ""
        return f"realtime{who}: " + ", ".join(got) + (f" ({'; '.join(self.notes)})" if self.notes else "")


def zmq_io_threads() -> list[int]:
    """Thread ids of this process's ZeroMQ I/O threads (libzmq names them ``ZMQbg/IO/N``; Linux)."""
    found = []
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return found
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm", encoding="ascii") as f:
                if f.read().startswith("ZMQbg/IO"):
                    found.append(int(tid))
        except (OSError, ValueError):  # the thread ended meanwhile
            continue
    return found


def request_realtime(priority: int = DEFAULT_PRIORITY, *, lock_memory: bool = True, inherit: bool = True,
                     who: str = "", zmq_io: bool = False) -> RealtimeResult:
    """Make the calling thread SCHED_FIFO at `priority` (and lock memory); never raises.

    `zmq_io`: the ZeroMQ I/O threads that exist now get the same priority (a context's thread starts
    with its first socket and names itself a moment later: ask after the sockets are made). Every message the
    thread sends or reads passes through them, so a real-time thread behind ordinary I/O threads
    is delayed as much as an ordinary one (bench/server_load.py found deadman trips so). Asked
    thread by thread from here, not through libzmq's THREAD_SCHED_POLICY, which aborts the
    process when the kernel refuses."""
    notes: list[str] = []
    fifo = False
    policy = os.SCHED_FIFO if inherit else os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
        fifo = True
    except PermissionError:
        notes.append("SCHED_FIFO: EPERM, needs CAP_SYS_NICE or an rtprio limit (see docs/gateway.md)")
    except (OSError, AttributeError) as exc:
        notes.append(f"SCHED_FIFO: {exc}")
    io = None
    if zmq_io and fifo:
        io = 0
        for tid in zmq_io_threads():
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(priority))
                io += 1
            except OSError as exc:
                notes.append(f"ZeroMQ I/O thread {tid}: {exc}")
    if not lock_memory:
        return RealtimeResult(fifo, None, tuple(notes), who, io)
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
    return RealtimeResult(fifo, mlock, tuple(notes), who, io)
