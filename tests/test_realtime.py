"""protocols/realtime.py: `--realtime` asks for SCHED_FIFO, never raises, and says what it got.

Both outcomes are real here: as root (or with an rtprio limit) the thread becomes SCHED_FIFO; in a
container without CAP_SYS_NICE it is refused with EPERM and the line says so.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest

from protocols.realtime import request_realtime, zmq_io_threads

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no sched_setscheduler on this OS")

RESET = getattr(os, "SCHED_RESET_ON_FORK", 0)


def _in_thread(fn):
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(fn()))
    t.start()
    t.join()
    return out


def test_only_the_asking_thread_is_real_time_and_what_it_starts_is_not():
    def ask() -> dict:
        result = request_realtime(10, lock_memory=False, inherit=False, who="test")
        child: dict = {}
        t = threading.Thread(target=lambda: child.update(policy=os.sched_getscheduler(0)))
        t.start()
        t.join()
        proc = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                              capture_output=True, text=True, check=True)
        return {"result": result, "mine": os.sched_getscheduler(0), "thread": child["policy"],
                "process": int(proc.stdout)}

    got = _in_thread(ask)
    result = got["result"]
    assert result.mlock is None and "mlockall" not in result.line()
    assert result.line().startswith("realtime test: SCHED_FIFO ")
    if result.fifo:
        assert got["mine"] & ~RESET == os.SCHED_FIFO
        assert got["thread"] == os.SCHED_OTHER and got["process"] == os.SCHED_OTHER
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the test's own thread was not touched
    else:
        assert "refused" in result.line() and result.notes
        assert got["mine"] == os.SCHED_OTHER


def test_a_refusal_is_a_note_not_an_exception():
    def ask() -> dict:
        return {"result": request_realtime(1000, lock_memory=False, inherit=False)}  # no such priority

    result = _in_thread(ask)["result"]
    assert not result.fifo and not result.granted
    assert "SCHED_FIFO" in result.notes[0] and "refused" in result.line()


def test_serve_realtime_makes_the_heartbeat_thread_real_time_not_the_caller():
    from experiment_server.gateway_link import GatewayLink

    probe = request_realtime(1, lock_memory=False, inherit=False)  # may we at all? (undone below)
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    before = len(zmq_io_threads())  # other contexts of this process (earlier tests) have theirs
    link = GatewayLink("127.0.0.1", 1, 2, realtime=True)  # nothing listens: the thread still runs
    try:
        # libzmq starts its I/O thread with the first socket and the thread names itself a moment
        # later (serve starts the link well after making it); a hang guard is the test's timeout.
        while len(zmq_io_threads()) <= before:
            time.sleep(0.001)
        granted = link.start()  # returns once the I/O thread has asked
        assert granted is not None and granted.fifo == probe.fifo and link.start() is granted
        assert "gateway link heartbeats: SCHED_FIFO" in granted.line()
        io_threads = zmq_io_threads()
        assert io_threads  # the link's context has one at least
        if probe.fifo:  # every message the heartbeats send passes through them
            assert granted.zmq_io == len(io_threads)
            assert all(os.sched_getscheduler(t) & ~RESET == os.SCHED_FIFO for t in io_threads)
        else:
            assert granted.zmq_io is None
        io = next(t for t in threading.enumerate() if t.name == "gateway-link-io")
        policy = os.sched_getscheduler(io.native_id) & ~RESET
        assert policy == (os.SCHED_FIFO if probe.fifo else os.SCHED_OTHER)
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        link.close()
        for t in zmq_io_threads():  # this process's other contexts too: the rest of the suite runs ordinary
            os.sched_setscheduler(t, os.SCHED_OTHER, os.sched_param(0))


def test_the_recorder_started_by_a_real_time_server_sets_itself_back_to_ordinary():
    code = "import os; {fix}print(os.sched_getscheduler(0))"
    fix = "from experiment_server.recording.worker import _ordinary; _ordinary(); "

    def ask() -> dict:
        result = request_realtime(10, lock_memory=False, who="test")  # inherited by what it starts
        try:
            run = [subprocess.run([sys.executable, "-c", code.format(fix=f)], capture_output=True, text=True,
                                  check=True).stdout for f in ("", fix)]
        finally:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return {"result": result, "plain": int(run[0]), "recorder": int(run[1])}

    got = _in_thread(ask)
    assert got["recorder"] == os.SCHED_OTHER
    assert got["plain"] == (os.SCHED_FIFO if got["result"].fifo else os.SCHED_OTHER)
