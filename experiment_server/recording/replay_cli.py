"""`comanip replay SESSION...`: show recorded sessions in the rerun viewer, one recording each.

Each session's own session.rrd is shown (rebuilt from its MCAP only when missing or damaged, or
with --rebuild). The native viewer is used where one can start; where none can (no display, or
it exits at once), or with --web, rerun's web viewer is served (loopback unless --web-host) and
its address printed, until Ctrl-C. `-o OUT.rrd` writes one session's recording, rebuilt from its
MCAP, instead. Every step that waits says what it waits for; nothing ends with exit 0 unshown.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from experiment_server.recording.replay import ReplaySource

_SENDERS: list[threading.Thread] = []  # the threads sending recordings (see the end of run)
NATIVE_AT_ONCE_S = 10.0  # a native viewer that fails within this of starting is a viewer that cannot start here


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sources", type=Path, nargs="+", metavar="SESSION",
                        help="session folders, their session.mcap, or .rrd files (several: one recording each)")
    parser.add_argument("-o", "--output", type=Path,
                        help="write one session's recording, rebuilt from its MCAP, to this .rrd instead of showing it")
    parser.add_argument("--rebuild", action="store_true",
                        help="rebuild each session.rrd from its MCAP even when it is intact")
    parser.add_argument("--rate", type=float, default=50.0, help="3D/plot rate of a rebuilt recording, Hz (MCAP keeps all)")
    parser.add_argument("--web", action="store_true", help="serve rerun's web viewer instead of opening the native one")
    parser.add_argument("--web-host", default="127.0.0.1",
                        help="address the web viewer and its recordings are served on (default loopback; "
                             "a lab address or 0.0.0.0 lets other PCs open them, without any password)")
    parser.add_argument("--web-port", type=int, default=9090, help="HTTP port of the web viewer page (0: any free port)")
    parser.add_argument("--grpc-port", type=int, default=9877,
                        help="port of the gRPC server holding the recordings for the web viewer (0: any free port)")


def _say(text: str) -> None:
    print(text, flush=True)


def _comanip_command() -> str:
    """The comanip command as an absolute path (the venv's bin is not always on PATH)."""
    local = Path(sys.executable).with_name("comanip")
    if local.exists():
        return str(local)
    return shutil.which("comanip") or f"{sys.executable} -m comanip"


def _stop_on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    from experiment_server.recording.replay import resolve_source

    try:
        sources = [resolve_source(p) for p in args.sources]
    except FileNotFoundError as exc:
        print(f"comanip replay: {exc}", file=sys.stderr)
        return 2
    if args.output is not None:
        return _write(args, sources)
    signal.signal(signal.SIGTERM, _stop_on_sigterm)  # stopped by a service manager: the viewer goes too
    # Ctrl-C stops it even when it was started with SIGINT ignored (a shell's background job, nohup):
    # Python keeps an inherited SIG_IGN, and "runs until Ctrl-C" would then run until killed.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    with tempfile.TemporaryDirectory(prefix="comanip-replay-") as scratch:
        try:
            code = _show(args, sources, Path(scratch))
        except KeyboardInterrupt:
            _say("stopped (Ctrl-C) before the recordings were shown")
            code = 130
    if any(t.is_alive() for t in _SENDERS):
        # a send to a receiver that died is stuck inside rerun, and rerun's exit handler would
        # wait for it for ever: everything is stopped and said, so end here
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _write(args: argparse.Namespace, sources: list[ReplaySource]) -> int:
    from experiment_server.recording.replay import mcap_to_rrd, shown
    from experiment_server.sessions import record_recording_copy

    if len(sources) != 1 or sources[0].mcap is None:
        print("comanip replay: -o writes one session's recording, rebuilt from its MCAP: give one session folder "
              "or session.mcap", file=sys.stderr)
        return 2
    mcap = sources[0].mcap
    _say(f"rebuilding the recording of {shown(mcap)} ...")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    n = mcap_to_rrd(mcap, args.output, rate_hz=args.rate)
    record_recording_copy(args.output, mcap)  # a withdrawal of the participant names this file
    _say(f"replayed {n} messages from {shown(mcap)} into {shown(args.output)}")
    _say(f"open it with: {_comanip_command()} replay {shown(args.output)}")
    return 0


def _show(args: argparse.Namespace, sources: list[ReplaySource], scratch: Path) -> int:
    from experiment_server.recording.replay import prepare, unique_recording_ids
    from experiment_server.recording.rerun_cli import ViewerError, display_problem

    unique_recording_ids(sources)
    try:
        rrds = [prepare(s, rebuild=args.rebuild, rate_hz=args.rate, say=_say, scratch=lambda: scratch)
                for s in sources]
    except FileNotFoundError as exc:
        print(f"comanip replay: {exc}", file=sys.stderr)
        return 2
    reason = None
    if not args.web:
        reason = display_problem()
        if reason is None:
            try:
                code, reason = _native(sources, rrds)
            except ViewerError as exc:
                code, reason = None, str(exc)
            if code is not None:
                return code
        _say(f"no native viewer: {reason}")
        _say("serving rerun's web viewer instead (--web asks for it directly)")
    try:
        return _web(args, sources, rrds)
    except ViewerError as exc:
        print(f"comanip replay: {exc}", file=sys.stderr)
        return 1


def _send_all(sources: list[ReplaySource], rrds: list[Path], url: str,
              failed: Callable[[], str | None]) -> None:
    """Send every recording; a receiver that stops meanwhile is a ViewerError saying what it said."""
    from experiment_server.recording.replay import send, shown
    from experiment_server.recording.rerun_cli import ViewerError

    for source, rrd in zip(sources, rrds):
        _say(f"  sending {source.name} ({shown(rrd)}, {rrd.stat().st_size / 1e6:.1f} MB) ...")
        errors: list[BaseException] = []

        def work(source=source, rrd=rrd) -> None:
            try:
                send(source, rrd, url, failed=failed, say=_say)
            except BaseException as exc:  # noqa: BLE001 - handed to the main thread below
                errors.append(exc)

        # on a thread, so that a receiver dying mid-send (rerun's send can then block) is seen here
        sender = threading.Thread(target=work, name="replay-send", daemon=True)
        _SENDERS.append(sender)
        sender.start()
        while sender.is_alive():
            sender.join(0.5)
            why = failed()
            if why is not None and sender.is_alive():
                raise ViewerError(why)
        if errors:
            if isinstance(errors[0], RuntimeError):
                raise ViewerError(str(errors[0])) from errors[0]
            raise errors[0]


def _native(sources: list[ReplaySource], rrds: list[Path]) -> tuple[int | None, str | None]:
    """Show the recordings in a native viewer until it is closed: (exit code, None), or
    (None, why) when the viewer cannot start here (then the web viewer is served)."""
    from experiment_server.recording.rerun_cli import NativeViewer, ViewerError

    viewer = NativeViewer(_say)

    def failed() -> str | None:
        code = viewer.process.exited()
        if code is None:
            return None
        return f"the rerun viewer exited at once (exit code {code}); it said:\n{viewer.process.tail()}"

    try:
        try:
            _send_all(sources, rrds, viewer.url, failed)
        except ViewerError as exc:
            viewer.stop()
            return None, str(exc)
        _say(f"showing {len(sources)} recording(s) in the rerun viewer (pid {viewer.process.pid}, {viewer.url}): "
             + ", ".join(s.name for s in sources))
        _say("close the viewer window, or press Ctrl-C here, to end")
        code = viewer.process.proc.wait()
    except KeyboardInterrupt:
        _say("stopping the viewer")
        viewer.stop()
        return 0, None
    except BaseException:
        viewer.stop()
        raise
    lived = time.monotonic() - viewer.process.started
    if code != 0 and lived < NATIVE_AT_ONCE_S:
        why = f"the rerun viewer exited at once (exit code {code}); it said:\n{viewer.process.tail()}"
        viewer.stop()
        return None, why
    viewer.stop()
    if code != 0:
        print(f"comanip replay: the rerun viewer ended with exit code {code}; it said:\n{viewer.process.tail()}",
              file=sys.stderr)
    return code, None


def _web(args: argparse.Namespace, sources: list[ReplaySource], rrds: list[Path]) -> int:
    from experiment_server.recording.rerun_cli import WebViewer

    total_mib = sum(r.stat().st_size for r in rrds) // (1 << 20)
    memory = f"{max(1024, 2 * total_mib + 512)}MiB"  # the server keeps every recording for each browser that opens it
    viewer = WebViewer(_say, host=args.web_host, web_port=args.web_port, grpc_port=args.grpc_port,
                       memory_limit=memory)
    try:
        _send_all(sources, rrds, viewer.url, viewer.failed)
        _say(f"serving {len(sources)} recording(s): " + ", ".join(s.name for s in sources))
        if args.web_host not in ("127.0.0.1", "::1", "localhost"):
            _say(f"  on {args.web_host}: anyone who can reach this PC on ports {viewer.web_port} and "
                 f"{viewer.grpc_port} can open these recordings")
        _say(f"open in a browser: {viewer.page_url}")
        _say("press Ctrl-C to stop serving")
        while (failure := viewer.failed()) is None:
            time.sleep(0.5)
        print(f"comanip replay: {failure}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        _say("stopped serving")
        return 0
    finally:
        viewer.stop()
