"""Live sinks beside the recording: what other instruments and viewers see while a session runs.

`LiveSinks(primary, sinks)` is the runner's recorder when `serve --lsl` or `--foxglove` is on: it
passes every hook to the primary recorder (the MCAP/rerun `FolderRecorder`) and then to each live
sink, with one log time for all of them, read once per message here (so an LSL marker and the
MCAP's record of the same event carry the same time, to the nanosecond).

A `LiveSink` never works on the session loop: its hooks put the message on a queue (a
`SimpleQueue.put`, which never blocks nor waits for the sink) and the sink's own thread does the
rest -- decoding, building streams, sending. The only cost on the loop is the enqueue. The
threads run at an ordinary, lowered priority (under `serve --realtime` they would inherit the
loop's SCHED_FIFO: they set themselves back to SCHED_OTHER, nice 5, before opening anything, so
the threads liblsl and foxglove-sdk start are ordinary too), so on a busy machine they wait, and
their queue grows (counted: `backlog_max`), rather than hold up a turn. A sink that fails is logged and stops; the
session and its recording go on.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from experiment_server.runner import NullRecorder, Recorder
from experiment_server.session import SetBegin, SetEnd, TrialEnd, TrialStart
from experiment_server.sessions import OpenSession
from protocols.codec import Encoder, Message

log = logging.getLogger("comanip.live")

_STOP = object()


LIVE_NICE = 5
"""The live sinks' threads yield to the session loop and the gateway (the recorder process runs at nice 5 too)."""


def _ordinary_thread() -> None:
    """This thread (and what it starts) off SCHED_FIFO and at nice LIVE_NICE: always allowed, Linux only."""
    if not hasattr(os, "sched_setscheduler"):
        return
    try:
        if os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # 0: the calling thread
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, max(os.getpriority(os.PRIO_PROCESS, tid), LIVE_NICE))
    except OSError as exc:
        log.warning("a live sink's thread keeps its priority: %s", exc)


class LiveSink(NullRecorder):
    """A recorder whose hooks only enqueue; `handle(kind, t_ns, item)` runs on the sink's thread.

    Kinds: `message` (item: (link, direction, Message, peer)), `trial_begin`, `trial_end`,
    `set_begin`, `set_end` (item: the record), `session_end` (item: the status), `clock_offset`
    (item: (peer, offset_ns)). `start()` runs on the thread before the first item (open sockets
    there: they are the sink's own); `stop()` after the last.
    """

    name = "live sink"
    links: frozenset[str] = frozenset({"stream", "headset", "gateway", "session"})
    """The links whose messages the sink wants (the others are not even enqueued)."""
    idle_s: float | None = None
    """Call `idle()` when the queue has been empty this long (None: never)."""

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self.failed: BaseException | None = None
        self.handled = 0
        self.backlog_max = 0
        self._ready = threading.Event()

    # --- the loop's side: enqueue only ---------------------------------------------------------

    def submit(self, kind: str, t_ns: int, item: Any) -> None:
        if self.failed is None:
            self._queue.put((kind, t_ns, item))

    def on_message(self, link: str, direction: str, message: Message, peer: str | None, *,
                   t_ns: int | None = None, data: bytes | None = None) -> None:
        if link in self.links:
            self.submit("message", t_ns if t_ns is not None else time.monotonic_ns(), (link, direction, message, peer))

    # --- lifecycle -----------------------------------------------------------------------------

    def open(self, ready_timeout_s: float = 30.0) -> None:
        """Start the sink's thread and wait until `start()` has run (its sockets are open)."""
        self._thread = threading.Thread(target=self._run, name=f"live-{self.name}", daemon=True)
        self._thread.start()
        self._ready.wait(ready_timeout_s)
        if self.failed is not None:
            raise RuntimeError(f"{self.name}: {self.failed}") from self.failed

    def close(self, timeout_s: float = 10.0) -> None:
        """Handle what is queued, then `stop()`; waits at most `timeout_s`."""
        if self._thread is None:
            return
        self._queue.put(_STOP)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("%s: still busy after %.0f s at close; left to end with the process", self.name, timeout_s)
        self._thread = None

    def _run(self) -> None:
        _ordinary_thread()
        try:
            self.start()
        except Exception as exc:  # noqa: BLE001 - reported by open()
            self.failed = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self.idle_s)
                except queue.Empty:
                    self.idle()
                    continue
                if item is _STOP:
                    break
                self.backlog_max = max(self.backlog_max, self._queue.qsize() + 1)
                self.handle(*item)
                self.handled += 1
            self.idle()
        except Exception as exc:  # noqa: BLE001 - a live view must never stop the session
            self.failed = exc
            log.error("%s stopped: %s (the session and its recording go on)", self.name, exc)
        finally:
            try:
                self.stop()
            except Exception as exc:  # noqa: BLE001
                log.warning("%s: failed to close: %s", self.name, exc)

    # --- the sink's thread ---------------------------------------------------------------------

    def start(self) -> None:
        """Open what the sink sends on (on its own thread)."""

    def describe(self) -> str:
        """One line for the operator: what is served where."""
        return self.name

    def mcap_messages(self, encoder: Encoder) -> list[Message]:
        """What the session's recording should hold about this sink (on `/<type>`), at the session's open."""
        return []

    def handle(self, kind: str, t_ns: int, item: Any) -> None:
        raise NotImplementedError

    def idle(self) -> None:
        """Called when nothing came for `idle_s` seconds, and once after the last item."""

    def stop(self) -> None:
        """Close what `start()` opened."""


class LiveSinks(NullRecorder):
    """The primary recorder and the live sinks behind one `Recorder`: every hook goes to all of them,
    with one log time. A failing live sink is logged once and left out; the primary's faults are the
    runner's (it logs them, as without live sinks)."""

    def __init__(self, primary: Recorder, sinks: Sequence[LiveSink], *,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.primary = primary
        self.sinks = list(sinks)
        self._clock_ns = clock_ns
        self._warned: set[str] = set()

    def _each(self, fn: Callable[[LiveSink], None]) -> None:
        for sink in self.sinks:
            try:
                fn(sink)
            except Exception as exc:  # noqa: BLE001 - a live sink must never stop the session
                if sink.name not in self._warned:
                    self._warned.add(sink.name)
                    log.warning("%s failed: %s", sink.name, exc)

    def on_session_open(self, session: OpenSession, resumed: bool) -> None:
        self.primary.on_session_open(session, resumed)
        encoder = Encoder(self._clock_ns)
        for sink in self.sinks:
            for message in sink.mcap_messages(encoder):
                self.primary.on_message("stream", "out", message, None, t_ns=self._clock_ns())

    def on_message(self, link: str, direction: str, message: Message, peer: str | None, *,
                   t_ns: int | None = None, data: bytes | None = None) -> None:
        t = self._clock_ns() if t_ns is None else t_ns
        self.primary.on_message(link, direction, message, peer, t_ns=t, data=data)
        self._each(lambda s: s.on_message(link, direction, message, peer, t_ns=t))

    def on_clock_offset(self, peer: str, offset_ns: int) -> None:
        self.primary.on_clock_offset(peer, offset_ns)
        t = self._clock_ns()
        self._each(lambda s: s.submit("clock_offset", t, (peer, offset_ns)))

    def _record(self, kind: str, record: Any, forward: Callable[[], None]) -> None:
        forward()
        t = self._clock_ns()
        self._each(lambda s: s.submit(kind, t, record))

    def on_set_begin(self, record: SetBegin) -> None:
        self._record("set_begin", record, lambda: self.primary.on_set_begin(record))

    def on_set_end(self, record: SetEnd) -> None:
        self._record("set_end", record, lambda: self.primary.on_set_end(record))

    def on_trial_begin(self, record: TrialStart) -> None:
        self._record("trial_begin", record, lambda: self.primary.on_trial_begin(record))

    def on_trial_end(self, record: TrialEnd) -> None:
        self._record("trial_end", record, lambda: self.primary.on_trial_end(record))

    def on_session_end(self, status: str) -> None:
        self._record("session_end", status, lambda: self.primary.on_session_end(status))

    def on_loop_health(self, summary: Mapping[str, Any]) -> None:
        self.primary.on_loop_health(summary)

    def on_link_rejections(self, counts: Mapping[str, Any]) -> None:
        self.primary.on_link_rejections(counts)

    def on_turn_end(self) -> None:
        self.primary.on_turn_end()

    def close(self) -> None:
        try:
            self.primary.close()
        finally:
            for sink in self.sinks:
                sink.close()

    def __getattr__(self, name: str) -> Any:
        # What serve and the tests ask of the recorder beyond the hooks (sync(), stats(), pid, ...).
        return getattr(self.primary, name)


def with_live_sinks(primary: Recorder, session: OpenSession, *, clock_ns: Callable[[], int],
                    lsl: Any = None, foxglove: tuple[str, int] | None = None, version: str = "") -> LiveSinks:
    """The primary recorder with the live sinks asked for, each opened (its thread and sockets)
    before this returns: `lsl` an `LslSettings`, `foxglove` the (host, port) to serve on."""
    sinks: list[LiveSink] = []
    try:
        if lsl is not None:
            from experiment_server.recording.lsl_outlets import LslOutlets

            sinks.append(LslOutlets(session, lsl, clock_ns=clock_ns, version=version))
            sinks[-1].open()
        if foxglove is not None:
            from experiment_server.recording.foxglove_live import FoxgloveLive
            from experiment_server.recording.scene import Workspace

            host, port = foxglove
            sinks.append(FoxgloveLive(Workspace.of_study(session.study), session_id=session.session_id,
                                      host=host, port=port))
            sinks[-1].open()
    except BaseException:
        for sink in sinks:
            sink.close()
        raise
    return LiveSinks(primary, sinks, clock_ns=clock_ns)
