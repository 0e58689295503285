"""`comanip serve`, `comanip session`, `comanip participant` and `comanip export`.

One module serves the four commands: `configure(parser)` picks the command by the name the
`comanip` dispatcher put in `parser.prog` ("comanip serve", ...). Every error a user can cause
(a bad study file, an unknown session or participant, a bad script, a port in use) is one line
on stderr and exit status 2, never a traceback.

`comanip serve` stops on SIGTERM, or on Ctrl-C: the first one pauses the session (a running task
is aborted and redone after resuming), journals it, closes the gateway link (the gateway stops the
base at once), prints one line saying where the session stands and how to resume it, and exits
130; a second Ctrl-C exits at once (everything committed is on disk already).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Any

from experiment_server.db import DbError
from experiment_server.participants import (ParticipantError, check_participant_id, held_elsewhere,
                                            new_participant_id, withdraw)
from experiment_server.sessions import (OpenSession, SessionError, SessionLock, create_session, open_db,
                                        open_session, outputs_holding, record_output, utc_now)
from experiment_server.study import StudyError, load_study
from protocols.links import bind_host_option, host_option, port_option

COMMAND_NAMES = ("serve", "session", "participant", "export")
DEFAULT_DATA = Path("data")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _command(parser: argparse.ArgumentParser) -> str:
    name = parser.prog.split()[-1]
    if name not in COMMAND_NAMES:
        raise ValueError(f"experiment_server.cli serves {COMMAND_NAMES}, not {name!r}")
    return name


def configure(parser: argparse.ArgumentParser) -> None:
    name = _command(parser)
    parser.set_defaults(command=name)
    if name == "serve":
        _serve_options(parser, session_positional=False)
    elif name == "session":
        sub = parser.add_subparsers(dest="action", required=True)
        p = sub.add_parser("new", help="make a session (and its plan) for a participant")
        p.add_argument("--study", type=Path, required=True, help="the study file (YAML)")
        _data_option(p)
        p.add_argument("--participant", required=True, help="participant id (from `comanip participant new`)")
        p.add_argument("--time-scale", type=float, default=1.0,
                       help="multiply the procedure's waits (pause, familiarization, dwell); tests and demos")
        p.add_argument("--another-session", action="store_true",
                       help="allow a second session for a participant who already has one")
        p = sub.add_parser("resume", help="run an interrupted session again (same as serve --session ID)")
        _serve_options(p, session_positional=True)
        p = sub.add_parser("list", help="list the sessions")
        _data_option(p)
    elif name == "participant":
        sub = parser.add_subparsers(dest="action", required=True)
        p = sub.add_parser("new", help="make a pseudonymous participant id")
        p.add_argument("--study", type=Path, required=True, help="the study file (YAML)")
        _data_option(p)
        p = sub.add_parser("list", help="list the participants")
        _data_option(p)
        p = sub.add_parser("withdraw", help="remove a participant's data (all sessions, all files); asks to type "
                                            "the id to confirm, or --yes")
        p.add_argument("participant_id")
        _data_option(p)
        p.add_argument("--yes", action="store_true", help="do not ask for confirmation (needed without a terminal)")
    else:
        parser.add_argument("out", type=Path, help="folder for trials.csv, tlx.csv, survey_answers.csv, ...")
        _data_option(parser)
        parser.add_argument("--session", action="append", help="only this session (repeatable)")


def _data_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="data directory (default: ./data)")


def _serve_options(p: argparse.ArgumentParser, *, session_positional: bool) -> None:
    if session_positional:
        p.add_argument("session", help="the session id")
        p.add_argument("--study", type=Path, help="the study file; must be the one the session began with")
    else:
        p.add_argument("--study", type=Path, help="the study file (YAML); not needed with --session")
        who = p.add_mutually_exclusive_group()
        who.add_argument("--session", help="run (resume) this existing session")
        who.add_argument("--participant", help="start a new session for this participant")
    _data_option(p)
    p.add_argument("--speed", type=float, default=1.0,
                   help="run on a simulated clock N times faster than real time, with the gateway --sim and "
                        "headset-sim given the same --speed (every wait, rate and timeout scales alike)")
    p.add_argument("--script", type=Path, help="run non-interactively, driven by this operator script")
    p.add_argument("--realtime", action="store_true",
                   help="ask for SCHED_FIFO for every thread of the server (the session loop 60, the gateway "
                        "link's heartbeats and ZeroMQ I/O 70; below the gateway's own loop), so other programs on "
                        "a busy PC cannot delay them; says what it got (docs/running-a-study.md)")
    p.add_argument("--host", default="127.0.0.1", type=bind_host_option(),
                   help="where the headset link binds: an address, a host name, an interface name or * "
                        "(default 127.0.0.1; off loopback needs --keys-dir)")
    p.add_argument("--headset-stream-port", type=port_option(allow_zero=True), default=5560,
                   help="0 = a free one (default 5560)")
    p.add_argument("--headset-request-port", type=port_option(allow_zero=True), default=5561,
                   help="0 = a free one (default 5561)")
    p.add_argument("--keys-dir", type=Path, help="CURVE keys for the headset link (needed off loopback)")
    p.add_argument("--gateway", default="127.0.0.1", type=host_option(),
                   help="the gateway's host alone, e.g. 192.168.1.20 or robot-pc (default 127.0.0.1)")
    p.add_argument("--gateway-command-port", type=port_option(), default=5571)
    p.add_argument("--gateway-state-port", type=port_option(), default=5570)
    p.add_argument("--gateway-keys", nargs=2, type=Path, metavar=("SECRET_FILE", "GATEWAY_PUBLIC_FILE"),
                   help="CURVE keys for the gateway link (needed off loopback)")
    p.add_argument("--no-record", action="store_true", help="do not write the MCAP/rerun recording")
    p.add_argument("--live", action="store_true", help="also stream the recording to a rerun viewer")
    p.add_argument("--lsl", action="store_true",
                   help="Lab Streaming Layer outlets (markers, CMO pose, robot state), as the study file's lsl: "
                        "section would (its settings apply; on this PC only unless it says network: lab)")
    p.add_argument("--foxglove", type=port_option(allow_zero=True), nargs="?", const=8765, metavar="PORT",
                   help="serve the session live to the Foxglove app on ws://127.0.0.1:PORT (default 8765)")


def run(args: argparse.Namespace) -> int:
    try:
        if args.command == "serve":
            return _serve(args)
        if args.command == "session":
            return {"new": _session_new, "resume": _serve, "list": _session_list}[args.action](args)
        if args.command == "participant":
            return {"new": _participant_new, "list": _participant_list, "withdraw": _participant_withdraw}[args.action](args)
        return _export(args)
    except (CliError, StudyError, SessionError, DbError, ParticipantError, OSError, ValueError) as exc:
        print(f"comanip {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C before a command had anything to save
        print(f"comanip {args.command}: interrupted; nothing was changed by this step", file=sys.stderr)
        return 130


# -- participants --------------------------------------------------------------------------


def _participant_new(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    with open_db(args.data) as db:
        db.bind_study(study.name)
        pid = new_participant_id()
        while db.participant(pid) is not None:
            pid = new_participant_id()
        index = db.add_participant(pid, study.name, utc_now())
    print(f"{pid}  (enrolment index {index}; keep any link to a person outside this data directory)")
    return 0


def _participant_list(args: argparse.Namespace) -> int:
    with open_db(args.data, create=False) as db:
        rows = db.participants()
        print(f"{'participant':<10} {'index':>5} {'sessions':>8}  consent")
        for r in rows:
            print(f"{r['participant_id']:<10} {r['enrolment_index']:>5} {r['sessions']:>8}  {r['consent'] or '-'}")
        print(f"{len(rows)} participant(s)")
    return 0


def _participant_withdraw(args: argparse.Namespace) -> int:
    pid = check_participant_id(args.participant_id)
    with open_db(args.data, create=False) as db:
        if db.participant(pid) is None:
            raise CliError(f"no participant {pid} in {db.path}")
        if not args.yes:
            sessions = [r["session_id"] for r in db.sessions(pid)]
            print(f"this removes participant {pid} and sessions {', '.join(sessions) or '(none)'}: every answer, "
                  "trial, recording and table. It cannot be undone.")
            for line in held_elsewhere(outputs_holding(args.data, pid, sessions)):
                print(line)
            if not sys.stdin.isatty():
                raise CliError("confirmation needed: run again with --yes")
            if input(f"type {pid} to confirm: ").strip().upper() != pid:
                print("not confirmed; nothing removed")
                return 1
        print(withdraw(db, args.data, pid).summary())
    return 0


# -- sessions ------------------------------------------------------------------------------


def _session_new(args: argparse.Namespace) -> int:
    study = load_study(args.study).scaled(args.time_scale)
    pid = check_participant_id(args.participant)
    with open_db(args.data) as db:
        s = create_session(db, args.data, study, pid, another=args.another_session)
    print(s.session_id)
    return 0


def _session_list(args: argparse.Namespace) -> int:
    with open_db(args.data, create=False) as db:
        rows = db.sessions()
        print(f"{'session':<16} {'participant':<10} {'status':<12} {'state':<22} {'tasks':>5} {'tlx':>3}  updated")
        for r in rows:
            print(f"{r['session_id']:<16} {r['participant_id']:<10} {r['status']:<12} {r['state']:<22} "
                  f"{r['completed_trials']:>5} {r['tlx']:>3}  {r['updated_utc']}")
        print(f"{len(rows)} session(s)")
    return 0


def _export(args: argparse.Namespace) -> int:
    from experiment_server.export import export_tables

    with open_db(args.data, create=False) as db:
        if args.session:
            for sid in args.session:
                if db.session(sid) is None:
                    raise CliError(f"no session {sid} in {db.path}")
        counts = export_tables(db, args.out, args.session)
        sessions = args.session or [r["session_id"] for r in db.sessions()]
    record_output(args.data, "export", args.out, sessions)  # a withdrawal will say this folder holds their rows
    for name, n in counts.items():
        print(f"{args.out / name}: {n} row(s)")
    return 0


# -- serve ---------------------------------------------------------------------------------


def _open_for_serving(args: argparse.Namespace, db: Any, study: Any) -> OpenSession:
    session_id = getattr(args, "session", None)
    if session_id:
        row = db.session(session_id)
        if row is not None and row.status != "running":
            # Checked before anything opens the folder: serving an ended session changes nothing.
            raise CliError(f"session {session_id} has ended ({row.status} at {row.ended_utc or row.updated_utc}); "
                           "there is nothing to serve. Its data: `comanip export OUT --session "
                           f"{session_id}`; a new session for the participant needs --another-session")
        return open_session(db, args.data, session_id, study=study)
    if study is None:
        raise CliError("give --study FILE for a new session, or --session ID to resume one")
    if args.participant:
        pid = check_participant_id(args.participant)
    else:
        db.bind_study(study.name)
        pid = new_participant_id()
        while db.participant(pid) is not None:
            pid = new_participant_id()
        db.add_participant(pid, study.name, utc_now())
    return create_session(db, args.data, study, pid)


def _serve(args: argparse.Namespace) -> int:
    from experiment_server.console import InteractiveConsole, ScriptedOperator, load_script, run_session
    from experiment_server.gateway_link import GatewayLink
    from experiment_server.runner import NullRecorder, Runner, gateway_tap, headset_tap
    from protocols.transport import CurveClientKeys
    from unity_bridge.config import ConfigError, HeadsetLinkConfig
    from unity_bridge.server import HeadsetLink

    import logging

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    rules = load_script(args.script) if args.script else None  # a bad script changes nothing
    try:
        link_config = HeadsetLinkConfig(host=args.host, stream_port=args.headset_stream_port,
                                        request_port=args.headset_request_port, keys_dir=args.keys_dir)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    from protocols.timebase import Timebase

    timebase = Timebase(args.speed)  # a bad --speed is a ValueError: one line, exit 2
    if not timebase.real_time and not (_loopback(args.gateway) and _loopback(args.host)):
        raise CliError("--speed is for simulated sessions on loopback (a real robot and headset run in real time)")
    gateway_keys = CurveClientKeys.load(*args.gateway_keys) if args.gateway_keys else None
    if gateway_keys is None and not _loopback(args.gateway):
        raise CliError(f"the gateway at {args.gateway} is off loopback: give --gateway-keys (CURVE)")
    if args.realtime:
        # Before any thread or process is started, so all of them inherit it: a thread that holds
        # the GIL must not be pre-empted by ordinary programs while the heartbeat thread waits for it
        # (priority inversion). The recorder process sets itself back to ordinary (bulk work).
        from protocols.realtime import SERVER_LOOP_PRIORITY, request_realtime

        loop_granted = request_realtime(SERVER_LOOP_PRIORITY, lock_memory=False, who="session loop")
    study = load_study(args.study) if args.study else None
    db = open_db(args.data, create=not getattr(args, "session", None))
    try:
        session = _open_for_serving(args, db, study)
    except BaseException:
        db.close()
        raise
    lock = SessionLock(session.folder)
    if not lock.acquire():
        raise CliError(f"session {session.session_id} is already being run by process {lock.holder()}")
    out = print
    out(f"session {session.session_id} participant {session.participant_id} "
        f"({'resuming at ' + session.row.state if session.row.steps else 'new'}); data in {args.data}")
    from experiment_server.recording.manifest import machine_label

    hosts = {"experiment_server": machine_label(session.study.host_name),
             "headset_link": f"{args.host}:{args.headset_stream_port}",
             "gateway": f"{args.gateway}:{args.gateway_command_port}"}
    recorder = NullRecorder() if args.no_record else _recorder(session, live=args.live, hosts=hosts,
                                                               clock=timebase)
    recorder = _live_sinks(args, session, recorder, timebase, out)
    try:
        headset = HeadsetLink(link_config, tap=headset_tap(recorder), clock_ns=timebase)
    except (ConfigError, OSError) as exc:
        recorder.close()
        raise CliError(f"headset link: {exc}") from None
    gateway = GatewayLink(args.gateway, args.gateway_command_port, args.gateway_state_port, keys=gateway_keys,
                          tap=gateway_tap(recorder), clock_ns=timebase, realtime=args.realtime)
    out(f"headset link: stream {args.host}:{headset.stream_port}, requests {args.host}:{headset.request_port}; "
        f"gateway {args.gateway}:{args.gateway_command_port} (state :{args.gateway_state_port})")
    runner = Runner(session, db, headset, gateway, recorder=recorder, clock_ns=timebase)
    operator = (ScriptedOperator(rules, out=out) if rules is not None else InteractiveConsole(out=out))
    stopping = {"flag": False, "interrupts": 0}

    def on_term(signum: int, frame: Any) -> None:
        stopping["flag"] = True

    def on_interrupt(signum: int, frame: Any) -> None:
        stopping["interrupts"] += 1
        if stopping["interrupts"] > 1:  # the second Ctrl-C: at once; every committed step is on disk
            os.write(2, b"\ncomanip serve: second Ctrl-C: exiting now; resume with the same command\n")
            os._exit(130)
        stopping["flag"] = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_interrupt)
    code = 0
    if args.realtime:
        out(loop_granted.line())
        link_granted = gateway.start()
        if link_granted is not None:
            out(link_granted.line())
    try:
        code = run_session(runner, operator, should_stop=lambda: stopping["flag"])
        if stopping["interrupts"]:
            code = 130
            out(_interrupted(runner, args))
    finally:
        runner.close()
        lock.release()
        db.close()
    if code == 130:
        return code
    with open_db(args.data) as db2:
        row = db2.session(session.session_id)
    if row is not None:
        out(f"session {session.session_id}: {row.status}, state {row.state}; tables in {session.folder / 'tables'}")
    return code


def _interrupted(runner: Any, args: argparse.Namespace) -> str:
    """Ctrl-C: pause the session (journaled; a running task is aborted), say where it stands.
    The robot stops when `runner.close()` says goodbye to the gateway right after."""
    if not runner.engine.ended and not runner.engine.paused:
        runner.operator("pause", {"reason": "Ctrl-C, the server is stopping"})
    if not runner.engine.ended:
        runner.operator("note", {"text": "the experiment server was stopped with Ctrl-C"})
    v = runner.view()
    where = v.state + (f", set {v.set_index + 1}/{v.n_sets}" if v.set_index is not None else "")
    if v.task_index is not None:
        where += f" task {v.task_index + 1}/{v.n_tasks}"
    if v.ended:
        return f"stopped (Ctrl-C): session {v.session_id} had ended ({v.ended_status}); the robot is stopped"
    return (f"stopped (Ctrl-C): session {v.session_id} paused in {where}, {v.completed_trials} tasks done; the robot "
            f"is stopped; resume with: comanip serve --session {v.session_id} --data {args.data}")


def _live_sinks(args: argparse.Namespace, session: OpenSession, recorder: Any, clock: Any, out: Any) -> Any:
    """The recorder, with the LSL outlets and the Foxglove server beside it when asked for (off the loop)."""
    study = session.study
    lsl = None
    if args.lsl or study.lsl_enabled:
        from experiment_server.recording.lsl_outlets import LslSettings

        lsl = LslSettings(enabled=True, network=study.lsl_network, rate_hz=study.lsl_rate_hz,
                          wait_for_recorder_s=study.lsl_wait_for_recorder_s)
    if lsl is None and args.foxglove is None:
        return recorder
    from experiment_server.recording.live import with_live_sinks

    try:
        live = with_live_sinks(recorder, session, clock_ns=clock, lsl=lsl, version=_version(),
                               foxglove=None if args.foxglove is None else ("127.0.0.1", args.foxglove))
    except Exception as exc:  # noqa: BLE001 - a port in use, liblsl missing: one line, exit 2
        recorder.close()
        raise CliError(f"live streams: {exc}") from None
    for sink in live.sinks:
        out(sink.describe())
    return live


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("comanip")
    except PackageNotFoundError:
        return ""


def _loopback(host: str) -> bool:
    from protocols.links import is_loopback_host

    return is_loopback_host(host)


def _recorder(session: OpenSession, *, live: bool, hosts: dict[str, str], clock: Any) -> Any:
    """The MCAP + rerun recorder (experiment_server.recording) behind the runner's hooks.

    A resumed session's earlier recording is salvaged and merged, never overwritten.
    """
    from experiment_server.recording.hooks import FolderRecorder

    study_copy = session.folder / "study.yaml"
    if not study_copy.exists():
        study_copy.write_text(session.row.study_text, encoding="utf-8")
    return FolderRecorder(session, study_path=study_copy, live=live, hosts=hosts, clock_ns=clock,
                          manifest_extra={"time_scale": session.row.time_scale, "speed": clock.speed})
