"""The I/O edge of the experiment server: one loop around the session engine.

Each turn of the loop (`Runner.step`): poll the headset link and the gateway link, turn what
they report into engine events (answers, acks, peer health), forward every CMO pose from the
gateway's state stream to the headset, run the completion rule on those poses for the running
attempt, let time pass in the engine (`tick`), refresh the task timer / pause countdown the
headset shows, and let the recorder hand over the turn's messages (`on_turn_end`). Operator actions come in through `Runner.operator` (from console.py).

Every engine step goes through `_apply`, which keeps the one rule crash safety rests on:
the step's records and the engine's new snapshot are committed to the study database in one
transaction first, and only then are its actions performed (messages published, gateway
commands sent, headset acks, recorder hooks). See docs/running-a-study.md.

Frame alignment (`alignment_points` from a headset) is answered here, not by the engine: it
changes no session state. The fit (unity_bridge/alignment.py) is pure; an accepted fit is
written to the session folder as alignment.json (atomically) and journaled as the session event
"alignment_stored" before the headset is told `alignment_result` ok; a refused fit writes nothing
and is answered with the reason.

The recorder plugs in through `Recorder` (hooks with no-op defaults in `NullRecorder`):
`on_message(link, direction, message, peer)` sees every message on every link ("stream" for
what the server publishes to headsets, "headset" for requests and replies, "gateway" for both
directions of the gateway link, "session" for session_event and operator_action), and the
trial/set/session hooks see the committed records. Hooks run on the loop, so a recorder only
hands work over (experiment_server/recording/hooks.py passes it to a recorder process).

The loop does only session work: the gateway link's socket I/O and the deadman heartbeat run
on the link's own thread (gateway_link.py), which tells the gateway `loop_stalled` when this
loop stops turning; recording runs in another process; the tables are exported when the
loop is over (`close`). Every turn's duration is measured (`LoopHealth`): its summary goes to
the recorder (manifest.json `server_loop`) and a turn over `SLOW_TURN_NS` is shown in the
console, at most once every `LOOP_WARNING_EVERY_NS`.
"""

from __future__ import annotations

import json
import logging
import math
import time
from array import array
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol

from experiment_server.completion import CompletionDetector, GoalPose
from experiment_server.db import StudyDb
from experiment_server.export import export_tables
from experiment_server.privacy import Redactor, notice, operator_texts
from experiment_server.gateway_link import (GatewayAcked, GatewayClock, GatewayHealth, GatewayLink, GatewayLost,
                                            GatewayState)
from experiment_server.session import (OPERATOR_ACTIONS, EventRecord, GatewayCommand, OperatorRecord, Publish,
                                       GatewaySeen, SessionEnd, SetBegin, SetEnd, Step, TrialEnd, TrialStart,
                                       Event)
from experiment_server.sessions import OpenSession, utc_now, write_json_atomic
from protocols.codec import Encoder, Message
from protocols.poses import planar
from protocols.schema import envelope_validator, message_types, payload_validator
from unity_bridge.alignment import AlignmentFit, AlignmentLimits, fit_from_payload
from unity_bridge.alignment import to_json as alignment_record
from unity_bridge.server import (ClockEstimated, HeadsetConnected, HeadsetDropped, HeadsetLink, HeadsetRejoined,
                                 HeadsetRequest)

__all__ = ["ALIGNMENT_FILE", "NullRecorder", "Recorder", "Runner", "RunnerView", "UnknownAction", "gateway_tap",
           "headset_tap"]

log = logging.getLogger("comanip.runner")

UI_TIMER_INTERVAL_NS = 100_000_000   # the headset's task timer and pause countdown, 10 Hz
SLOW_TURN_NS = 50_000_000            # a loop turn this long is slow work on the loop: counted and shown
LOOP_WARNING_EVERY_NS = 10_000_000_000  # the console's slow-loop warning, at most once every 10 s
TYPED_ACTIONS = ("tlx", "survey")     # answers typed at the console
ALIGNMENT_FILE = "alignment.json"     # the accepted headset <- tracking fit, in the session folder


class UnknownAction(ValueError):
    """An operator action the server does not know (nothing is done or recorded)."""


class Recorder(Protocol):
    """What the runner tells a recorder. Every hook is called after the commit it reports."""

    def on_session_open(self, session: OpenSession, resumed: bool) -> None: ...
    def on_message(self, link: str, direction: str, message: Message, peer: str | None, *,
                   t_ns: int | None = None, data: bytes | None = None) -> None:
        """`t_ns`: when it was sent or received (server clock; None = now); `data`: its bytes on the wire, if known."""
    def on_clock_offset(self, peer: str, offset_ns: int) -> None: ...
    def on_set_begin(self, record: SetBegin) -> None: ...
    def on_set_end(self, record: SetEnd) -> None: ...
    def on_trial_begin(self, record: TrialStart) -> None: ...
    def on_trial_end(self, record: TrialEnd) -> None: ...
    def on_session_end(self, status: str) -> None: ...
    def on_loop_health(self, summary: Mapping[str, Any]) -> None:
        """The session loop's turn times (`LoopHealth.summary`), when the runner closes."""
    def on_link_rejections(self, counts: Mapping[str, Any]) -> None:
        """Frames the links refused, {link: {peer: {reason: count}}} (`Runner.link_rejections`), at close."""
    def on_turn_end(self) -> None:
        """The loop finished a turn: hand over what this turn produced (a recorder may batch per turn)."""
    def close(self) -> None: ...


class NullRecorder:
    """The default recorder: does nothing. Subclass it and override the hooks you need."""

    def on_session_open(self, session: OpenSession, resumed: bool) -> None:
        pass

    def on_message(self, link: str, direction: str, message: Message, peer: str | None, *,
                   t_ns: int | None = None, data: bytes | None = None) -> None:
        pass

    def on_clock_offset(self, peer: str, offset_ns: int) -> None:
        pass

    def on_set_begin(self, record: SetBegin) -> None:
        pass

    def on_set_end(self, record: SetEnd) -> None:
        pass

    def on_trial_begin(self, record: TrialStart) -> None:
        pass

    def on_trial_end(self, record: TrialEnd) -> None:
        pass

    def on_session_end(self, status: str) -> None:
        pass

    def on_loop_health(self, summary: Mapping[str, Any]) -> None:
        pass

    def on_link_rejections(self, counts: Mapping[str, Any]) -> None:
        pass

    def on_turn_end(self) -> None:
        pass

    def close(self) -> None:
        pass


class LoopHealth:
    """The session loop's turn times, and the console's warning about slow ones.

    Every turn is kept (4 bytes each, ~3 MB an hour) for exact percentiles. A turn over `slow_ns`
    makes a new `warning` at most once every `warn_every_ns` (the console shows it when it changes).
    """

    def __init__(self, slow_ns: int = SLOW_TURN_NS, warn_every_ns: int = LOOP_WARNING_EVERY_NS,
                 stall_s: float = 1.0) -> None:
        self.slow_ns = slow_ns
        self.warn_every_ns = warn_every_ns
        self.stall_s = stall_s
        self._turns_ms = array("f")
        self.over = 0
        self.max_ns = 0
        self.warning = ""
        self._warned_ns: int | None = None
        self._slow_unwarned = 0

    def add(self, turn_ns: int, now_ns: int) -> None:
        self._turns_ms.append(turn_ns / 1e6)
        if turn_ns > self.max_ns:
            self.max_ns = turn_ns
        if turn_ns <= self.slow_ns:
            return
        self.over += 1
        self._slow_unwarned += 1
        if self._warned_ns is not None and now_ns - self._warned_ns < self.warn_every_ns:
            return
        since = "" if self._warned_ns is None else f" ({self._slow_unwarned} over 50 ms since the last warning)"
        self.warning = (f"slow server loop: a turn took {turn_ns / 1e6:.0f} ms{since}; {self.over} of {self.turns} "
                        f"turns so far. The robot stops only if the loop stops for {self.stall_s:.1f} s "
                        "(slow disk or a busy PC?)")
        self._warned_ns = now_ns
        self._slow_unwarned = 0

    @property
    def turns(self) -> int:
        return len(self._turns_ms)

    def summary(self) -> dict[str, Any]:
        """manifest.json `server_loop`: p50, p99 (nearest rank), max (ms) and the turns over 50 ms."""
        ordered = sorted(self._turns_ms)
        n = len(ordered)

        def rank(q: float) -> float | None:
            return None if n == 0 else round(float(ordered[max(0, math.ceil(q * n) - 1)]), 3)
        return {"turn_ms_p50": rank(0.50), "turn_ms_p99": rank(0.99), "turn_ms_max": round(self.max_ns / 1e6, 3),
                "turns_over_50ms": self.over, "turns": n}


@dataclass(frozen=True)
class RunnerView:
    """What the console shows and what a script's conditions are judged on."""

    session_id: str
    participant_id: str
    state: str
    paused: bool
    pause_reason: str
    set_index: int | None
    n_sets: int
    task_index: int | None
    n_tasks: int
    task: str | None
    attempt: int | None
    condition: str | None
    trial_elapsed_s: float | None
    timer_s: float | None
    completed_trials: int
    headsets: tuple[str, ...]
    gateway: GatewayHealth
    prompt: Mapping[str, Any] | None
    ended: bool
    ended_status: str | None
    refusal: str = ""  # the gateway's last refusal of the condition being applied
    applying: str = ""  # the condition being applied (or re-applied after a restart) and its step
    gateway_answer: tuple[int, Mapping[str, Any] | None] = (0, None)  # (count, latest) answer to an operator command
    alignment: str = ""  # frame alignment: "" none yet, else how the last one went
    loop_warning: str = ""  # the latest slow-loop warning; changes at most once every 10 s
    start_distance_m: float | None = None  # the go waits for the CMO at the task's start, this far away


class Runner:
    """Runs one session on real links. Call `begin()` once, then `step()` until `finished`."""

    def __init__(self, session: OpenSession, db: StudyDb, headset: HeadsetLink, gateway: GatewayLink, *,
                 recorder: Recorder | None = None, clock_ns: Callable[[], int] = time.monotonic_ns,
                 utc: Callable[[], str] = utc_now, alignment_limits: AlignmentLimits | None = None) -> None:
        self.session = session
        self.db = db
        self.headset = headset
        self.gateway = gateway
        self.recorder: Recorder = recorder if recorder is not None else NullRecorder()
        self._clock_ns = clock_ns
        wall_s = getattr(clock_ns, "wall_s", None)  # a protocols.timebase.Timebase: socket waits are wall time
        self._wall_s: Callable[[float], float] = wall_s if callable(wall_s) else (lambda s: s)
        self._utc = utc
        self.engine = session.engine()
        self.study = session.study
        self.resumed = session.row.steps > 0
        self._journal = Encoder(clock_ns)
        # Free text typed in this session (a resumed one's too) is redacted in the recording if the study says so.
        self.redactor = Redactor(self.study.free_text, operator_texts(db, [session.session_id]))
        self.privacy_notice = notice(self.study.free_text, self.study.free_text_reason)
        """What the console says once per session about the notes it stores (experiment_server/privacy.py)."""
        self._detector: CompletionDetector | None = None
        self._detector_key: tuple[int, int, int] | None = None
        self._headset_live = False
        self._gateway_ready = False
        self._next_ui_ns = 0
        self.headset.set_session_id(session.session_id)
        self.finished = False
        self.loop = LoopHealth(stall_s=gateway.loop_stall_ns / 1e9)
        self._turn_start_ns: int | None = None
        self._turn_idle_ns = 0
        self.alignment_limits = alignment_limits or AlignmentLimits()
        self._alignment = self._stored_alignment()
        # Compile every validator now: compiling one on its first use mid-session takes long enough
        # (tens of ms each on a busy PC) to starve the heartbeat the gateway's deadman watches.
        envelope_validator()
        for name in message_types():
            payload_validator(name)

    # -- lifecycle ---------------------------------------------------------------------------

    def begin(self) -> Step:
        """Announce a new session, or restore an interrupted one (its running task becomes a new attempt)."""
        try:
            self.recorder.on_session_open(self.session, self.resumed)
        except Exception as exc:  # noqa: BLE001 - a recording fault must never stop a session
            log.warning("recorder failed to open: %s", exc)
        now = self._clock_ns()
        if self.resumed:
            step = self._apply(self.engine.handle(Event("restarted"), now))
        else:
            step = self._apply(self.engine.start(now))
        self.finished = self.engine.ended
        return step

    def close(self) -> None:
        """Say goodbye to the gateway and close the links (the loop is over), journal what the links
        refused, then write the session's tables and close the recorder with the loop's health."""
        rejections: dict[str, Any] = {}
        try:
            self.gateway.close("experiment server stopped")
            self.headset.close()
            rejections = self.link_rejections()
            if rejections:
                # Journaled (study.db and the recording's session_event) as well as in manifest.json.
                try:
                    self._apply(Step(True, "", self.engine.state, records=(
                        EventRecord("link_rejections", self.engine.state, rejections),)))
                except Exception as exc:  # noqa: BLE001 - e.g. the participant was withdrawn meanwhile
                    log.warning("link rejections not journaled (%s): %s", exc, rejections)
            export_tables(self.db, self.session.folder / "tables", [self.session.session_id])
        finally:
            try:
                self.recorder.on_loop_health(self.loop.summary())
                self.recorder.on_link_rejections(rejections)
            except Exception as exc:  # noqa: BLE001 - a recording fault must never stop a session
                log.warning("recorder failed on the loop health: %s", exc)
            self.recorder.close()

    def link_rejections(self) -> dict[str, Any]:
        """Frames this server refused during the session, {link: {peer: {reason: count}}}, plus the
        CURVE handshakes refused on the headset link, and under `gateway` what the gateway refused
        since it started (its latest gateway_state that said); {} when nothing was refused."""
        stats = self.headset.stats()
        out: dict[str, Any] = {}
        if stats.rejected_by_peer:
            out["headset.requests"] = stats.rejected_by_peer
        if stats.curve_refused:
            out["headset.curve_refused"] = stats.curve_refused
        rejections = getattr(self.gateway, "rejections", None)
        if callable(rejections):
            out.update(rejections())
        gateway_counts = getattr(self.gateway, "gateway_rejections", None)
        if gateway_counts:
            out["gateway"] = dict(gateway_counts)
        return out

    # -- the loop ----------------------------------------------------------------------------

    def step(self, timeout_ms: int = 5) -> None:
        """One turn: links, health, completion, timers, headset UI. Waits at most `timeout_ms` for the headset.

        A turn lasts from one `step` to the next (what the caller does in between, e.g. operator
        actions, is part of it), less the time spent waiting idle for the headset link.
        """
        start = self._clock_ns()
        if self._turn_start_ns is not None:
            self.loop.add(start - self._turn_start_ns - self._turn_idle_ns, start)
        self._turn_start_ns = start
        self._turn(max(0, int(timeout_ms)))

    def _turn(self, wait_ms: int) -> None:
        t0 = self._clock_ns()
        headset_events = self.headset.poll(max(1, round(self._wall_s(wait_ms / 1000) * 1000)) if wait_ms else 0)
        self._turn_idle_ns = min(wait_ms * 1_000_000, self._clock_ns() - t0)
        for ev in headset_events:
            self._on_headset(ev)
        for gev in self.gateway.poll(0):
            self._on_gateway(gev)
        self._health()
        now = self._clock_ns()
        for st in self.engine.tick(now, self.gateway.latest_cmo(), self._gateway_seen()):
            self._apply(st)
        self._ui(now)
        self.finished = self.engine.ended
        try:
            self.recorder.on_turn_end()
        except Exception as exc:  # noqa: BLE001 - a recording fault must never stop a session
            log.warning("recorder failed at the end of a turn: %s", exc)

    def operator(self, action: str, args: Mapping[str, Any] | None = None) -> Step:
        """An operator action from the console or a script; unknown actions raise UnknownAction."""
        args = dict(args or {})
        self.redactor.learn(args)  # before any record of it (or quoting it) reaches the recorder
        if action == "tlx":
            event = Event("tlx_answered", {**args, "source": "console"})
        elif action == "survey":
            prompt = self.engine.current_prompt()
            qid = prompt["questionnaire"] if prompt and prompt["kind"] == "survey" else args.get("questionnaire")
            event = Event("survey_answered", {"questionnaire": qid, **args, "source": "console"})
        elif action in OPERATOR_ACTIONS:
            event = Event(action, args)
        else:
            raise UnknownAction(f"unknown operator action {action!r}; known: "
                                f"{', '.join((*OPERATOR_ACTIONS, *TYPED_ACTIONS))}")
        step = self._apply(self.engine.handle(event, self._clock_ns()))
        if step.accepted and action in TYPED_ACTIONS:
            # Answered on paper: a headset joining later must not be asked again.
            self.headset.retract("tlx_prompt" if action == "tlx" else "survey_prompt")
        return step

    def view(self) -> RunnerView:
        now = self._clock_ns()
        e = self.engine
        snap = e.snapshot()
        trial = snap["trial"] if snap["state"] == "task_go" else None
        set_index = snap["set_index"]
        condition = None if set_index is None else self.session.plan.sets[set_index].condition
        task = None
        if set_index is not None and snap["task_index"] is not None:
            task = self.session.plan.sets[set_index].tasks[snap["task_index"]].task
        return RunnerView(
            session_id=self.session.session_id, participant_id=self.session.participant_id, state=snap["state"],
            paused=snap["paused"], pause_reason=snap["pause_reason"], set_index=set_index,
            n_sets=self.session.plan.n_sets, task_index=snap["task_index"],
            n_tasks=len(self.session.plan.sets[0].tasks), task=task,
            attempt=None if trial is None else trial["attempt"], condition=condition,
            trial_elapsed_s=None if trial is None else (now - trial["go_ns"]) / 1e9,
            timer_s=e.timer_seconds(snap, now), completed_trials=snap["completed_trials"],
            headsets=tuple(c.client_id for c in self.headset.clients() if c.live), gateway=self.gateway.health(),
            prompt=e.current_prompt(), ended=e.ended, ended_status=snap["ended_status"],
            refusal=e.change_refusal, applying=e.describe_change(), gateway_answer=e.operator_answer,
            alignment=self._alignment, loop_warning=self.loop.warning, start_distance_m=e.start_distance_m)

    # -- commit, then act --------------------------------------------------------------------

    def _apply(self, step: Step) -> Step:
        if step.records or step.accepted:
            self.db.commit_step(self.session.session_id, self.engine.snapshot(), step.records,
                                now_ns=self._clock_ns(), utc=self._utc())
        for rec in step.records:
            self._after_commit(rec)
        for act in step.actions:
            if isinstance(act, Publish):
                self.headset.publish(act.type, act.payload)
            elif isinstance(act, GatewayCommand):
                self.gateway.send_command(act.command, act.condition, act.reason, act.purpose)
        return step

    def _after_commit(self, rec: Any) -> None:
        try:
            self._report(rec)
        except Exception as exc:  # noqa: BLE001 - a recording fault must never stop a session
            log.warning("recorder failed on %s: %s", type(rec).__name__, exc)

    def _report(self, rec: Any) -> None:
        r = self.recorder
        red = self.redactor  # the recording gets the study file's privacy.free_text; study.db has the text
        if isinstance(rec, EventRecord):
            r.on_message("session", "out", self._journal.message(
                "session_event", {"event": rec.event[:64], "state": rec.state[:48], "detail": red.value(rec.detail)}),
                None)
        elif isinstance(rec, OperatorRecord):
            r.on_message("session", "out", self._journal.message(
                "operator_action", {"action": rec.action[:48], "args": red.args(rec.args), "ok": rec.ok,
                                    "reason": red.text(rec.reason)[:256]}), None)
        elif isinstance(rec, TrialStart):
            r.on_trial_begin(rec)
        elif isinstance(rec, TrialEnd):
            r.on_trial_end(replace(rec, reason=red.text(rec.reason)) if rec.reason else rec)
        elif isinstance(rec, SetBegin):
            r.on_set_begin(rec)
        elif isinstance(rec, SetEnd):
            r.on_set_end(rec)
        elif isinstance(rec, SessionEnd):
            r.on_session_end(rec.status)

    def _feed(self, name: str, args: Mapping[str, Any] | None = None) -> Step:
        return self._apply(self.engine.handle(Event(name, dict(args or {})), self._clock_ns()))

    # -- links -> events -----------------------------------------------------------------------

    def _on_headset(self, ev: Any) -> None:
        if isinstance(ev, (HeadsetConnected, HeadsetRejoined)):
            self._resend_pending(ev.client_id)
            return  # presence is judged in _health from the live clients
        if isinstance(ev, HeadsetDropped):
            return
        if isinstance(ev, ClockEstimated):
            self._clock_offset(ev.client_id, ev.estimate.offset_ns)
        elif isinstance(ev, HeadsetRequest):
            msg, p = ev.message, ev.message.payload
            if msg.type == "tlx_answer":
                step = self._feed("tlx_answered", {"set_index": p["set_index"], "ratings": p["ratings"],
                                                   "pairwise_choices": p["pairwise_choices"],
                                                   "prompt_id": p["prompt_id"], "source": "headset"})
            elif msg.type == "survey_answer":
                step = self._feed("survey_answered", {"questionnaire": p["questionnaire"], "answers": p["answers"],
                                                      "prompt_id": p["prompt_id"], "source": "headset"})
            elif msg.type == "alignment_points":
                self._align(ev.client_id, msg)
                return
            else:
                self.headset.ack(ev.client_id, msg, False, f"{msg.type} is not handled by the experiment server")
                return
            self.headset.ack(ev.client_id, msg, step.accepted, step.reason[:256])

    # -- frame alignment ---------------------------------------------------------------------

    def _align(self, client_id: str, msg: Message) -> None:
        """Fit headset <- tracking; an accepted fit is on disk and journaled before the headset hears ok."""
        fit = fit_from_payload(msg.payload, self.alignment_limits)
        payload = fit.to_payload()
        if fit.ok:
            try:
                self._store_alignment(client_id, msg.payload, fit)
            except OSError as exc:
                log.error("could not store the frame alignment: %s", exc)
                payload = {**payload, "ok": False, "reason": f"the server could not store the alignment: {exc}"[:256]}
        if payload["ok"]:
            self._alignment = (f"aligned by {client_id}, RMS {fit.rms_residual_m * 100:.1f} cm "
                               f"over {fit.n_points} points")
        else:
            self._alignment = f"refused: {payload['reason']}"
            log.warning("frame alignment from %s refused: %s", client_id, payload["reason"])
        self.headset.reply(client_id, "alignment_result", payload)

    def _store_alignment(self, client_id: str, points: dict[str, Any], fit: AlignmentFit) -> None:
        now = self._clock_ns()
        record = alignment_record(fit, points, self.alignment_limits, t_ns=now)
        write_json_atomic(self.session.folder / ALIGNMENT_FILE, {**record, "client_id": client_id,
                                                                 "session_id": self.session.session_id})
        result = fit.to_payload()
        self._apply(Step(True, "", self.engine.state, records=(EventRecord("alignment_stored", self.engine.state, {
            "client_id": client_id, "file": ALIGNMENT_FILE, "n_points": fit.n_points,
            "rms_residual_m": fit.rms_residual_m, "max_residual_m": fit.max_residual_m,
            "rotation": result["rotation"], "translation": result["translation"]}),)))

    def _resend_pending(self, client_id: str) -> None:
        """A headset (re)joined: send again what it must act on (docs/protocol.md), the open
        prompt, and ask it to align the frames while the session has no accepted alignment."""
        if self.engine.ended:
            return
        for topic in ("survey_prompt", "tlx_prompt"):
            self.headset.resend(topic)
        if not self._alignment.startswith("aligned"):
            self.headset.request_alignment(client_id)

    def _gateway_seen(self) -> GatewaySeen | None:
        """The gateway's latest state, if fresh: the engine judges stops and gateway restarts on it."""
        health, latest = self.gateway.health(), self.gateway.latest
        if not health.fresh or latest is None or health.supervisor is None:
            return None
        return GatewaySeen(int(latest.payload["tick"]), health.supervisor, health.stop_reasons, health.condition)

    def _stored_alignment(self) -> str:
        """What the console shows about an alignment stored by an earlier run of this session."""
        path = self.session.folder / ALIGNMENT_FILE
        try:
            stored = json.loads(path.read_text(encoding="utf-8"))
            rms = float(stored["result"]["rms_residual_m"])
        except FileNotFoundError:
            return ""
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.warning("%s is unreadable (%s): align the frames again", path, exc)
            return f"{ALIGNMENT_FILE} is unreadable: align again"
        return f"aligned (stored), RMS {rms * 100:.1f} cm"

    def _on_gateway(self, ev: Any) -> None:
        if isinstance(ev, GatewayState):
            # Every pose is forwarded (the recording's /cmo_pose is what the analysis reads).
            cmo = ev.message.payload["cmo_pose"]
            self.headset.publish("cmo_pose", cmo)
            self._completion(ev.t_recv_ns, cmo)
        elif isinstance(ev, GatewayAcked):
            self._feed("gateway_ack", {"purpose": ev.purpose, "command": ev.command, "command_id": ev.command_id,
                                       "ok": ev.ok, "reason": ev.reason, "supervisor": ev.supervisor})
        elif isinstance(ev, GatewayLost):
            self._feed("gateway_ack", {"purpose": ev.purpose, "command": ev.command, "command_id": ev.command_id,
                                       "ok": False, "reason": "no ack from the gateway", "supervisor": "UNKNOWN"})
        elif isinstance(ev, GatewayClock):
            est = ev.estimate
            self.headset.publish("clock_offset", {"peer": "gateway", "offset_ns": est.offset_ns,
                                                  "delay_ns": est.delay_ns, "samples": est.samples})
            self._clock_offset("gateway", est.offset_ns)

    def _clock_offset(self, peer: str, offset_ns: int) -> None:
        try:
            self.recorder.on_clock_offset(peer, offset_ns)
        except Exception as exc:  # noqa: BLE001 - a recording fault must never stop a session
            log.warning("recorder failed on a clock offset: %s", exc)

    def _health(self) -> None:
        live = any(c.live for c in self.headset.clients())
        if live != self._headset_live:
            self._headset_live = live
            self._feed("headset_connected" if live else "headset_dropped")
        health = self.gateway.health()
        if health.ready != self._gateway_ready:
            self._gateway_ready = health.ready
            if health.ready:
                self._feed("gateway_ready", {"supervisor": health.supervisor})
            else:
                self._feed("gateway_stopped", {"reason": health.why_not_ready()})

    def _completion(self, t_ns: int, cmo: dict[str, Any]) -> None:
        trial = self.engine.trial
        if trial is None:
            self._detector, self._detector_key = None, None
            return
        key = (trial["set_index"], trial["task_index"], trial["attempt"])
        if key != self._detector_key:
            gx, gy, gyaw = trial["goal"]
            rule = self.study.completion
            self._detector = CompletionDetector(
                GoalPose(gx, gy, gyaw), position_tolerance_m=rule.position_tolerance_m,
                yaw_tolerance_rad=math.radians(rule.yaw_tolerance_deg), dwell_ns=int(self.study.dwell_s * 1e9))
            self._detector_key = key
        if t_ns <= trial["go_ns"]:
            return
        x, y, yaw = planar(cmo)
        assert self._detector is not None
        done = self._detector.update(t_ns, x, y, yaw)
        if done is not None:
            self._feed("task_completed", {"set_index": key[0], "task_index": key[1], "attempt": key[2],
                                          "entered_ns": done.entered_ns, "confirmed_ns": done.confirmed_ns,
                                          "path_length_m": done.path_length_m})

    def _ui(self, now: int) -> None:
        if now < self._next_ui_ns or self.engine.paused:
            return
        self._next_ui_ns = now + UI_TIMER_INTERVAL_NS
        state = self.engine.state
        if state == "task_go":
            trial = self.engine.trial
            if trial is not None:
                self.headset.publish("ui_prompt", {"kind": "timer", "text": "", "countdown_s": None,
                                                   "timer_s": max(0.0, (now - trial["go_ns"]) / 1e9)})
        elif state == "task_pause":
            left = self.engine.timer_remaining_ns(now)
            if left is not None:
                self.headset.publish("ui_prompt", {"kind": "pause", "text": "Next task in", "timer_s": None,
                                                   "countdown_s": left / 1e9})


def headset_tap(recorder: Recorder) -> Callable[[str, str, Message], None]:
    """HeadsetLink's tap -> `Recorder.on_message` ("stream" for publishes, "headset" for requests/replies)."""
    def tap(direction: str, peer: str, message: Message) -> None:
        try:
            if peer == "*":
                recorder.on_message("stream", direction, message, None)
            else:
                recorder.on_message("headset", direction, message, peer)
        except Exception as exc:  # noqa: BLE001 - a recording fault must never stop a session
            log.warning("recorder failed on %s: %s", message.type, exc)
    return tap


def gateway_tap(recorder: Recorder) -> Callable[[str, Message, int, bytes], None]:
    """GatewayLink's tap -> `Recorder.on_message("gateway", ...)`, with the time the message crossed the
    link's socket (its I/O thread saw it then; the loop passes it on later) and its wire bytes."""
    def tap(direction: str, message: Message, t_ns: int, data: bytes) -> None:
        try:
            recorder.on_message("gateway", direction, message, "gateway", t_ns=t_ns, data=data)
        except Exception as exc:  # noqa: BLE001 - a recording fault must never stop a session
            log.warning("recorder failed on %s: %s", message.type, exc)
    return tap
