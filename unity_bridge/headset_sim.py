"""A headset simulator that connects exactly as the Unity app does.

Same sockets (SUB subscribed to every stream topic + DEALER, both connecting, CURVE
client when keys are given), same messages (hello, heartbeats, clock pongs, answers),
same client rules (docs/protocol.md): each frame drains the SUB completely and keeps the
newest message per topic — never ZMQ_CONFLATE, which NetMQ lacks and which breaks
multipart frames — and clock pings are answered the moment they arrive, not at the next
frame, so the server's offset estimate is not biased by the frame period.

Prompts (tlx_prompt, survey_prompt) are answered by a policy: `ScriptedPolicy` (seeded,
deterministic, optional fixed answers from a script file) or `StdinPolicy` (typed).

Frame alignment as the app does it: `send_alignment(pairs)` sends (tracking point, headset
point) pairs as `alignment_points`; the server's `alignment_result` lands in `replies`. An
`alignment_result` refusing with ALIGNMENT_NEEDED is the server asking for an alignment (on
every (re)join while the session has none): `alignment_requested` is then set, and
`comanip headset-sim --align` sends its pairs again.

After a server restart (a `not_welcomed` ack), an answer the old server never acked is sent
again once welcomed, as the Unity app's answer queue does.
`cmo_corners` gives the CMO top's corners at a tracked pose (the app's AddAlignmentCorner) and
`SIM_ALIGNMENT.pairs` where a headset whose tracking space is that known transform away would
see them, with noise (`--align`).
Used as a library (`HeadsetSim`) by tests, the benchmark and the demo, and as
`comanip headset-sim`.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import random
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence, TextIO

import zmq

from protocols.codec import PROTOCOL_VERSION, Encoder, Inbox, Message, encode_message
from protocols.headset_rules import ALIGNMENT_NEEDED, HELLO_RETRY_MS, NOT_WELCOMED, SERVER_SILENT_MS
from protocols.links import HEADSET_REQUEST_PORT, HEADSET_STREAM_PORT, parse_endpoint, port_option
from protocols.poses import yaw_quaternion
from protocols.timebase import Timebase, wall_seconds
from protocols.transport import (REQUEST_OPTIONS, STREAM_OPTIONS, CurveClientKeys, connect_url,
                                 make_socket)
from unity_bridge.server import reply_types, stream_types

TLX_SUBSCALES = ("mental", "physical", "temporal", "performance", "effort", "frustration")
SCALE_RANGE = {"semantic_differential_7": (1, 7), "likert_5": (1, 5)}
HELLO_RETRY_NS = HELLO_RETRY_MS * 1_000_000
SOFTWARE = "comanip-headset-sim 0.1.0"


class ScriptError(ValueError):
    """A bad answer script; the message names the file and the field."""


# ---------------------------------------------------------------------------- alignment points

Point = tuple[float, float, float]
CMO_TOP_M = (1.37, 0.55)  # the paper's CMO, length x width (the Unity component's defaults)


def _rotate(q: Sequence[float], v: Sequence[float]) -> Point:
    """Quaternion (x, y, z, w) applied to a vector: v + 2w (u x v) + 2 u x (u x v)."""
    ux, uy, uz, w = q
    vx, vy, vz = v
    cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    ccx, ccy, ccz = uy * cz - uz * cy, uz * cx - ux * cz, ux * cy - uy * cx
    return (vx + 2 * (w * cx + ccx), vy + 2 * (w * cy + ccy), vz + 2 * (w * cz + ccz))


def cmo_corners(cmo_pose: dict | None, length_m: float = CMO_TOP_M[0], width_m: float = CMO_TOP_M[1]) -> list[Point]:
    """The CMO top's corners (front-left, front-right, back-right, back-left) in the tracking
    world at a `cmo_pose` PoseInFrame (None: the CMO at the origin), as the app's
    AddAlignmentCorner computes the tracking point of each touched corner."""
    pose = cmo_pose["pose"] if cmo_pose else {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                               "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    o, c = pose["orientation"], pose["position"]
    q = (o["x"], o["y"], o["z"], o["w"])
    a, b = length_m / 2, width_m / 2
    out = []
    for offset in ((a, b, 0.0), (a, -b, 0.0), (-a, -b, 0.0), (-a, b, 0.0)):
        rx, ry, rz = _rotate(q, offset)
        out.append((c["x"] + rx, c["y"] + ry, c["z"] + rz))
    return out


@dataclass(frozen=True, slots=True)
class KnownAlignment:
    """A headset tracking space this far from the tracking world: headset = R(yaw) p + t."""

    yaw_deg: float
    translation: Point

    @property
    def rotation(self) -> tuple[float, float, float, float]:
        return yaw_quaternion(math.radians(self.yaw_deg))

    def pairs(self, tracking: Sequence[Point], noise_m: float = 0.0,
              rng: random.Random | None = None) -> list[tuple[Point, Point]]:
        """(tracking point, where the headset sees it) for each point, with Gaussian noise
        of `noise_m` per axis on the headset side (the controller's touch is not exact)."""
        rng = rng or random.Random(0)
        out = []
        for p in tracking:
            r = _rotate(self.rotation, p)
            h = tuple(r[i] + self.translation[i] + rng.gauss(0.0, noise_m) for i in range(3))
            out.append((tuple(float(v) for v in p), h))
        return out  # type: ignore[return-value]


SIM_ALIGNMENT = KnownAlignment(yaw_deg=30.0, translation=(0.8, -1.5, 0.05))
"""What `comanip headset-sim --align` pretends: the headset's tracking space turned 30 deg, moved."""


# ---------------------------------------------------------------------------- policies

class AnswerPolicy(Protocol):
    def answer(self, prompt: Message, now_ns: int) -> dict | None:
        """The answer payload for a pending prompt, or None if not ready yet (asked again next frame)."""

    def refused(self, prompt: Message, reason: str) -> bool:
        """The server refused our answer; True to answer the prompt again."""


def _tlx_random(rng: random.Random, prompt: dict) -> dict:
    ratings = {s["id"]: rng.randrange(0, 101, 5) for s in prompt["subscales"]}
    choices = [rng.choice(pair) for pair in prompt["pairs"]] if prompt["weighted"] else []
    return {"prompt_id": prompt["prompt_id"], "set_index": prompt["set_index"], "ratings": ratings,
            "pairwise_choices": choices}


def _survey_random(rng: random.Random, prompt: dict) -> dict:
    answers = {}
    for item in prompt["items"]:
        lo, hi = SCALE_RANGE[item["scale"]]
        answers[item["id"]] = rng.randint(lo, hi)
    return {"prompt_id": prompt["prompt_id"], "questionnaire": prompt["questionnaire"], "answers": answers}


class ScriptedPolicy:
    """Seeded answers, the same for the same seed and prompt: each prompt gets its own
    generator seeded from (seed, prompt type, prompt_id), so answers do not depend on timing
    or on which prompts came before. Fixed answers from a script override the random ones."""

    def __init__(self, seed: int = 0, *, answer_delay_s: float = 0.0,
                 tlx: dict[str, dict] | None = None, survey: dict[str, dict] | None = None) -> None:
        self.seed = seed
        self.answer_delay_ns = int(answer_delay_s * 1e9)
        self.tlx = tlx or {}
        self.survey = survey or {}
        self._first_seen: dict[tuple[str, str], int] = {}

    def answer(self, prompt: Message, now_ns: int) -> dict | None:
        p = prompt.payload
        key = (prompt.type, p["prompt_id"])
        first = self._first_seen.setdefault(key, now_ns)
        if now_ns - first < self.answer_delay_ns:
            return None
        rng = random.Random(f"{self.seed}:{prompt.type}:{p['prompt_id']}")
        if prompt.type == "tlx_prompt":
            out = _tlx_random(rng, p)
            fixed = self.tlx.get(p["prompt_id"], self.tlx.get(f"set-{p['set_index']}", self.tlx.get("*")))
            if fixed:
                out["ratings"] = dict(fixed)
            return out
        out = _survey_random(rng, p)
        fixed = self.survey.get(p["prompt_id"], self.survey.get(p["questionnaire"], self.survey.get("*")))
        if fixed:
            out["answers"].update({k: v for k, v in fixed.items() if k in out["answers"]})
        return out

    def refused(self, prompt: Message, reason: str) -> bool:
        return False  # the same seed gives the same answer: asking again would loop


def load_script(path: str | Path) -> ScriptedPolicy:
    """Read an answer script (YAML or JSON):

        seed: 7                  # random answers for anything not fixed below
        answer_delay_s: 1.5      # think time before answering each prompt
        tlx:                     # prompt_id, set-N (the set index) or "*" -> the six ratings
          "*": {mental: 40, physical: 70, temporal: 35, performance: 20, effort: 60, frustration: 15}
        survey:                  # prompt_id, questionnaire (pre, post) or "*" -> item id -> scale point
          pre: {trustworthy: 5}

    A live prompt id counts the prompts shown (`pre-1`, `tlx-0-2`), so a script names the
    questionnaire or the set instead.
    """
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScriptError(f"{p}: cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ScriptError(f"{p}: not valid YAML/JSON: {exc}") from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ScriptError(f"{p}: expected a mapping at the top level")
    unknown = sorted(set(data) - {"seed", "answer_delay_s", "tlx", "survey"})
    if unknown:
        raise ScriptError(f"{p}: unknown field(s) {', '.join(map(str, unknown))}; known: seed, answer_delay_s, tlx, survey")
    seed = data.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ScriptError(f"{p}: seed: must be an integer, got {seed!r}")
    delay = data.get("answer_delay_s", 0.0)
    if not isinstance(delay, (int, float)) or isinstance(delay, bool) or delay < 0:
        raise ScriptError(f"{p}: answer_delay_s: must be a number >= 0, got {delay!r}")
    tlx = data.get("tlx") or {}
    if not isinstance(tlx, dict):
        raise ScriptError(f"{p}: tlx: must map prompt ids to ratings")
    for pid, ratings in tlx.items():
        if not isinstance(ratings, dict) or set(ratings) != set(TLX_SUBSCALES):
            raise ScriptError(f"{p}: tlx.{pid}: must give exactly {', '.join(TLX_SUBSCALES)}")
        for k, v in ratings.items():
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= 100 or v % 5:
                raise ScriptError(f"{p}: tlx.{pid}.{k}: must be 0..100 in steps of 5, got {v!r}")
    survey = data.get("survey") or {}
    if not isinstance(survey, dict):
        raise ScriptError(f"{p}: survey: must map prompt ids to answers")
    for pid, answers in survey.items():
        if not isinstance(answers, dict):
            raise ScriptError(f"{p}: survey.{pid}: must map item ids to scale points")
        for k, v in answers.items():
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 7:
                raise ScriptError(f"{p}: survey.{pid}.{k}: must be a scale point 1..7, got {v!r}")
    return ScriptedPolicy(seed, answer_delay_s=float(delay), tlx={str(k): v for k, v in tlx.items()},
                          survey={str(k): v for k, v in survey.items()})


class StdinPolicy:
    """Answers typed by a person: one question per line, re-asked until the value is valid.
    Lines are read on a thread so the simulator keeps heartbeating while nobody types."""

    def __init__(self, stream: TextIO = sys.stdin, out: Callable[[str], None] = print) -> None:
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._out = out
        self._form: tuple[tuple[str, str], list[tuple[str, str, int, int, int]], dict] | None = None
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: TextIO) -> None:
        for line in stream:
            self._lines.put(line.strip())
        self._lines.put(None)

    def _start(self, prompt: Message) -> None:
        p = prompt.payload
        if prompt.type == "tlx_prompt":
            qs = [(s["id"], f"{s['label']}: {s['question']} [{s['anchor_low']} 0 .. 100 {s['anchor_high']}, steps of 5]",
                   0, 100, 5) for s in p["subscales"]]
            qs += [(f"pair{i}", f"Which contributed more: 1 = {a}, 2 = {b}?", 1, 2, 1)
                   for i, (a, b) in enumerate(p["pairs"])] if p["weighted"] else []
        else:
            qs = []
            for item in p["items"]:
                lo, hi = SCALE_RANGE[item["scale"]]
                qs.append((item["id"], f"{item['text']} [{lo} = {item['anchor_low']} .. {hi} = {item['anchor_high']}]",
                           lo, hi, 1))
        self._form = ((prompt.type, p["prompt_id"]), qs, {})
        self._out(f"--- {prompt.type} {p['prompt_id']}: type one answer per line")
        self._out(qs[0][1])

    def answer(self, prompt: Message, now_ns: int) -> dict | None:
        key = (prompt.type, prompt.payload["prompt_id"])
        if self._form is None or self._form[0] != key:
            self._start(prompt)
        assert self._form is not None
        _, qs, got = self._form
        while len(got) < len(qs):
            try:
                line = self._lines.get_nowait()
            except queue.Empty:
                return None
            if line is None:
                return None
            qid, text, lo, hi, step = qs[len(got)]
            try:
                value = int(line)
                if not lo <= value <= hi or (value - lo) % step:
                    raise ValueError
            except ValueError:
                self._out(f"  {line!r} is not one of {lo}..{hi} in steps of {step}; again:")
                self._out(text)
                continue
            got[qid] = value
            if len(got) < len(qs):
                self._out(qs[len(got)][1])
        self._form = None
        p = prompt.payload
        if prompt.type == "tlx_prompt":
            choices = [pair[got[f"pair{i}"] - 1] for i, pair in enumerate(p["pairs"])] if p["weighted"] else []
            return {"prompt_id": p["prompt_id"], "set_index": p["set_index"],
                    "ratings": {s: got[s] for s in TLX_SUBSCALES}, "pairwise_choices": choices}
        return {"prompt_id": p["prompt_id"], "questionnaire": p["questionnaire"],
                "answers": {item["id"]: got[item["id"]] for item in p["items"]}}

    def refused(self, prompt: Message, reason: str) -> bool:
        self._out(f"  the server refused the answer ({reason}); please answer again")
        return True


# ---------------------------------------------------------------------------- simulator

@dataclass(frozen=True, slots=True)
class Received:
    """A stream message and when it arrived (our clock, ns)."""

    message: Message
    t_recv_ns: int


PROMPT_ANSWER = {"tlx_prompt": "tlx_answer", "survey_prompt": "survey_answer"}


class HeadsetSim:
    """One simulated headset. Call `step()` once per frame (it waits up to `frame_ms`).

    `clock_ns` is the headset's own monotonic clock: tests inject an offset to check the
    server's estimate. `out` receives one line per thing worth printing (None = silent).
    """

    def __init__(self, host: str = "127.0.0.1", stream_port: int = HEADSET_STREAM_PORT,
                 request_port: int = HEADSET_REQUEST_PORT, *, client_id: str = "headset-sim",
                 keys: CurveClientKeys | None = None, clock_ns: Callable[[], int] = time.monotonic_ns,
                 policy: AnswerPolicy | None = None, versions: tuple[int, int] = (PROTOCOL_VERSION, PROTOCOL_VERSION),
                 on_stream: Callable[[Received], None] | None = None,
                 out: Callable[[str], None] | None = None, context: zmq.Context | None = None) -> None:
        self.host, self.stream_port, self.request_port = host, stream_port, request_port
        self.client_id = client_id
        self.keys = keys
        self.policy = policy if policy is not None else ScriptedPolicy()
        self.versions = versions
        self._clock_ns = clock_ns
        self._wall_s = wall_seconds(clock_ns)  # frames and timers are clock time; socket waits are wall time
        self._on_stream = on_stream
        self._out = out
        self._own_ctx = context is None
        self._ctx = context or zmq.Context()
        self._stream_inbox = Inbox("headset.stream", expected=stream_types())
        self._reply_inbox = Inbox("headset.requests", expected=reply_types())
        self._sub: zmq.Socket | None = None
        self._dealer: zmq.Socket | None = None
        self._poller = zmq.Poller()
        self._encoder = Encoder(clock_ns)
        # What the simulator saw, for tests and printing.
        self.welcome: Message | None = None
        self.welcomed = False
        self.latest: dict[str, Received] = {}
        self.stream_counts: Counter[str] = Counter()
        self.acks: dict[int, Message] = {}
        self.replies: list[Message] = []
        self.pongs: list[tuple[Message, int]] = []
        self.pings_answered = 0
        self.sent: dict[int, Message] = {}
        self.send_failures = 0
        self.connections = 0
        self.alignment_requested = False  # the server asked for the frames' alignment (ALIGNMENT_NEEDED)
        self._alignment_outstanding = False  # our alignment_points are on their way: a request crossed them
        self._answered: set[tuple[str, str]] = set()
        self._answer_seq: dict[int, Message] = {}
        self._heartbeat_ns = 250_000_000
        self._next_heartbeat_ns = 0
        self._next_hello_ns = 0
        self._last_from_server_ns = 0
        self._last_pose_print_ns = 0

    # ------------------------------------------------------------------ lifecycle

    @property
    def connected(self) -> bool:
        return self._dealer is not None

    def connect(self) -> None:
        """Open both sockets and start saying hello (answered by welcome once the server is up)."""
        if self._dealer is not None:
            return
        sub = make_socket(self._ctx, zmq.SUB, STREAM_OPTIONS, client_keys=self.keys)
        for topic in sorted(stream_types()):
            sub.setsockopt(zmq.SUBSCRIBE, topic.encode())
        dealer = make_socket(self._ctx, zmq.DEALER, REQUEST_OPTIONS, client_keys=self.keys)
        # IMMEDIATE: no queueing onto a connection still being set up, so hellos sent while
        # the server is away do not pile up and arrive in a burst (NetMQ: DelayAttachOnConnect).
        dealer.setsockopt(zmq.IMMEDIATE, 1)
        sub.connect(connect_url(self.host, self.stream_port))
        dealer.connect(connect_url(self.host, self.request_port))
        self._sub, self._dealer = sub, dealer
        self._poller.register(dealer, zmq.POLLIN)
        self._poller.register(sub, zmq.POLLIN)
        self.welcomed = False
        self._next_hello_ns = self._clock_ns()
        self.connections += 1
        self._say(f"connecting to {self.host} stream :{self.stream_port} requests :{self.request_port}"
                  f"{' (CURVE)' if self.keys else ''} as {self.client_id}")

    def drop(self) -> None:
        """Vanish without goodbye, like a headset that lost Wi-Fi or crashed."""
        for s in (self._sub, self._dealer):
            if s is not None:
                self._poller.unregister(s)
                s.close(0)
        self._sub = self._dealer = None
        self.welcomed = False
        self._say("dropped the connection")

    def rejoin(self) -> None:
        if self._dealer is not None:
            self.drop()
        self.connect()

    def close(self, goodbye: bool = True, *, wait_ms: float = 500.0) -> None:
        """Leave; with `goodbye`, say so and wait (up to wait_ms) for the ack, because
        LINGER 0 would otherwise discard the goodbye with the socket."""
        if goodbye and self._dealer is not None:
            # Even if our welcome is still in flight: the server ignores a goodbye it cannot place.
            sent = self.send("goodbye", {"client_id": self.client_id, "reason": "simulator closed"})
            end = time.monotonic() + wait_ms / 1000.0
            while sent is not None and sent.seq not in self.acks and time.monotonic() < end:
                if self._dealer.poll(10):
                    self._drain_dealer()
        if self._dealer is not None:
            self.drop()
        if self._own_ctx:
            self._ctx.term()

    def __enter__(self) -> HeadsetSim:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ sending

    def send(self, type_name: str, payload: dict) -> Message | None:
        """Send one request; None if the link could not take it (not connected yet)."""
        if self._dealer is None:
            return None
        msg = self._encoder.message(type_name, payload)
        try:
            self._dealer.send(encode_message(msg), flags=zmq.NOBLOCK)
        except zmq.Again:
            self.send_failures += 1
            return None
        self.sent[msg.seq] = msg
        return msg

    def send_alignment(self, pairs: Sequence[tuple[Sequence[float], Sequence[float]]]) -> Message | None:
        """Send (tracking point, headset point) pairs, both in protocol axes, as `alignment_points`;
        the server answers `alignment_result` (see `alignment_result()`)."""
        def xyz(v: Sequence[float]) -> dict[str, float]:
            x, y, z = (float(c) for c in v)
            return {"x": x, "y": y, "z": z}

        sent = self.send("alignment_points", {"pairs": [{"tracking": xyz(t), "headset": xyz(h)} for t, h in pairs]})
        if sent is not None:
            self._alignment_outstanding = True
            self._say(f"sent {len(pairs)} alignment pairs")
        return sent

    def alignment_result(self) -> Message | None:
        """The latest `alignment_result` from the server, if any."""
        return next((r for r in reversed(self.replies) if r.type == "alignment_result"), None)

    def ping_server(self, ping_id: int = 0) -> Message | None:
        return self.send("clock_ping", {"ping_id": ping_id, "t1_ns": self._clock_ns()})

    def _hello(self) -> bool:
        lo, hi = self.versions
        sent = self.send("hello", {"client_id": self.client_id, "role": "headset_sim", "min_version": lo,
                                   "max_version": hi, "software": SOFTWARE})
        return sent is not None

    # ------------------------------------------------------------------ one frame

    def step(self, frame_ms: float = 0.0, *, eager: bool = False) -> list[Received]:
        """One frame: for up to `frame_ms`, answer requests from the server as they arrive;
        then drain the stream and keep the newest message per topic. `eager` ends the frame
        as soon as stream data is waiting (the benchmark uses it to time arrivals)."""
        if self._dealer is None:
            time.sleep(self._wall_s(frame_ms / 1000.0))
            return []
        end = self._clock_ns() + int(frame_ms * 1e6)
        while True:
            self._timers()
            now = self._clock_ns()
            wait_ms = max(0.0, self._wall_s((min(end, self._next_due_ns()) - now) / 1e9) * 1e3)
            ready = dict(self._poller.poll(wait_ms))
            if self._dealer in ready:
                self._drain_dealer()
            if self._sub in ready and eager:
                break
            if self._clock_ns() >= end:
                break
        newest = self._drain_stream()
        self._answer_prompts()
        self._timers()
        return newest

    def _next_due_ns(self) -> int:
        return self._next_heartbeat_ns if self.welcomed else self._next_hello_ns

    def _timers(self) -> None:
        now = self._clock_ns()
        if self._dealer is None:
            return
        if self.welcomed:
            if now - self._last_from_server_ns > max(4 * self._heartbeat_ns, SERVER_SILENT_MS * 1_000_000):
                self._say("server silent: saying hello again")
                self.welcomed = False
                self._next_hello_ns = now
            elif now >= self._next_heartbeat_ns:
                self.send("heartbeat", {"client_id": self.client_id, "status": "ok"})
                self._next_heartbeat_ns = now + self._heartbeat_ns
        if not self.welcomed and now >= self._next_hello_ns:
            # Not sent = the connection is not up yet (IMMEDIATE): try again very soon.
            self._next_hello_ns = now + (HELLO_RETRY_NS if self._hello() else 20_000_000)

    def _drain_dealer(self) -> None:
        assert self._dealer is not None
        while True:
            try:
                data = self._dealer.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            t_recv = self._clock_ns()
            msg = self._reply_inbox.accept(data, "server")
            if msg is None:
                continue
            self._last_from_server_ns = t_recv
            p = msg.payload
            if msg.type == "clock_ping":  # answer at once: t2 at receipt, t3 at send
                self.send("clock_pong", {"ping_id": p["ping_id"], "t1_ns": p["t1_ns"], "t2_ns": t_recv,
                                         "t3_ns": self._clock_ns()})
                self.pings_answered += 1
            elif msg.type == "welcome":
                self._on_welcome(msg, t_recv)
            elif msg.type == "ack":
                self._on_ack(msg)
            elif msg.type == "clock_pong":
                self.pongs.append((msg, t_recv))
            else:
                self.replies.append(msg)
                if msg.type == "alignment_result":
                    if not p["ok"] and p["reason"].startswith(ALIGNMENT_NEEDED[:16]):
                        self.alignment_requested = not self._alignment_outstanding
                    else:
                        self._alignment_outstanding = False
                self._say(f"{msg.type}: {json.dumps(p, sort_keys=True)}")

    def _on_welcome(self, msg: Message, now: int) -> None:
        p = msg.payload
        self.welcome = msg
        if not p["accepted"]:
            self._say(f"welcome refused: {p['reason']}")
            self._next_hello_ns = now + 10 * HELLO_RETRY_NS
            return
        if not self.welcomed:
            self._say(f"welcomed by {p['server_id']} (protocol {p['version']}, session {p['session_id']})")
            self._alignment_outstanding = False  # a restarted server never got (or answers) points sent before
        self.welcomed = True
        self._heartbeat_ns = p["heartbeat_interval_ms"] * 1_000_000
        self._next_heartbeat_ns = now + self._heartbeat_ns

    def _on_ack(self, msg: Message) -> None:
        p = msg.payload
        self.acks[p["ack_seq"]] = msg
        if not p["ok"] and p["reason"] == NOT_WELCOMED:
            if self.welcomed:
                self._say("server does not know us (it restarted or dropped us): saying hello again")
            self.welcomed = False
            self._next_hello_ns = self._clock_ns()
            unheard = self._answer_seq.pop(p["ack_seq"], None)
            if unheard is not None:  # never reached the session: answer it again once welcomed
                self._answered.discard((unheard.type, unheard.payload["prompt_id"]))
            return
        answered = self._answer_seq.pop(p["ack_seq"], None)
        if answered is not None and not p["ok"]:
            self._say(f"{p['ack_type']} refused: {p['reason']}")
            if self.policy.refused(answered, p["reason"]):
                self._answered.discard((answered.type, answered.payload["prompt_id"]))
        elif answered is not None:
            self._say(f"{p['ack_type']} accepted")

    def _drain_stream(self) -> list[Received]:
        assert self._sub is not None
        newest: dict[str, Received] = {}
        while True:
            try:
                frames = self._sub.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            t_recv = self._clock_ns()
            if len(frames) != 2:
                self._stream_inbox.reject("malformed", f"expected [topic, json], got {len(frames)} frames", "server")
                continue
            msg = self._stream_inbox.accept(frames[1], "server")
            if msg is None:
                continue
            if frames[0].decode("utf-8", "replace") != msg.type:
                self._stream_inbox.reject("malformed", f"topic {frames[0]!r} but type {msg.type!r}", "server")
                continue
            rec = Received(msg, t_recv)
            self.stream_counts[msg.type] += 1
            if self._on_stream:
                self._on_stream(rec)
            newest[msg.type] = rec
        for topic, rec in newest.items():
            self.latest[topic] = rec
            self._print_stream(rec)
        return list(newest.values())

    def _answer_prompts(self) -> None:
        if not self.welcomed:
            return
        for prompt_type, answer_type in PROMPT_ANSWER.items():
            rec = self.latest.get(prompt_type)
            if rec is None:
                continue
            key = (prompt_type, rec.message.payload["prompt_id"])
            if key in self._answered:
                continue
            payload = self.policy.answer(rec.message, self._clock_ns())
            if payload is None:
                continue
            sent = self.send(answer_type, payload)
            if sent is not None:
                self._answered.add(key)
                self._answer_seq[sent.seq] = rec.message
                self._say(f"answered {prompt_type} {key[1]}: {json.dumps(payload, sort_keys=True)}")

    # ------------------------------------------------------------------ printing

    def _say(self, line: str) -> None:
        if self._out is not None:
            self._out(f"[{self.client_id}] {line}")

    def _print_stream(self, rec: Received) -> None:
        if self._out is None:
            return
        m = rec.message
        if m.type == "cmo_pose":  # 120 Hz: at most one line a second
            if rec.t_recv_ns - self._last_pose_print_ns < 1_000_000_000:
                return
            self._last_pose_print_ns = rec.t_recv_ns
            pos = m.payload["pose"]["position"]
            self._say(f"cmo_pose x={pos['x']:.3f} y={pos['y']:.3f} z={pos['z']:.3f} "
                      f"({self.stream_counts['cmo_pose']} received)")
            return
        self._say(f"{m.type} #{m.seq}: {json.dumps(m.payload, sort_keys=True)}")

    # ------------------------------------------------------------------ stats

    def stats(self) -> dict[str, Any]:
        return {"stream": dict(self.stream_counts), "rejected": dict(self._stream_inbox.rejected
                                                                     + self._reply_inbox.rejected),
                "acks": len(self.acks), "pings_answered": self.pings_answered, "connections": self.connections}


# ---------------------------------------------------------------------------- CLI

def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", default="127.0.0.1", metavar="ENDPOINT",
                        help="the server: host, host:stream_port or tcp://host:stream_port (default 127.0.0.1:%d)"
                             % HEADSET_STREAM_PORT)
    parser.add_argument("--request-port", type=port_option(), default=None,
                        help="request port (default: stream port + 1)")
    parser.add_argument("--client-id", default="headset-sim", help="device name sent in hello (never a person's)")
    parser.add_argument("--keys", type=Path, default=None, metavar="DIR",
                        help="CURVE: DIR/CLIENT_ID.key_secret (this headset) and DIR/server.key (the server)")
    answers = parser.add_mutually_exclusive_group()
    answers.add_argument("--script", type=Path, default=None, metavar="FILE",
                         help="answer script (YAML/JSON: seed, answer_delay_s, tlx, survey)")
    answers.add_argument("--stdin", action="store_true", help="type the answers to prompts")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scripted answers (default 0)")
    parser.add_argument("--drop-after", type=float, default=None, metavar="S",
                        help="drop the connection (no goodbye) S seconds after being welcomed")
    parser.add_argument("--rejoin-after", type=float, default=None, metavar="S",
                        help="with --drop-after: reconnect S seconds after dropping")
    parser.add_argument("--clock-offset-ms", type=float, default=0.0,
                        help="pretend the headset clock is this far ahead of ours (to see clock sync work)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="exit after S seconds (clock time)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="run on the simulated clock of a --speed N session (the server's and gateway's N)")
    parser.add_argument("--until-ended", action="store_true",
                        help="exit (with goodbye) once session_state says the session ended")
    parser.add_argument("--fps", type=float, default=72.0, help="frames per second (default 72, the Quest's)")
    parser.add_argument("--align", action="store_true",
                        help="once welcomed, and again whenever the server asks, send the CMO's four corners as "
                             "alignment pairs of a headset space "
                             f"turned {SIM_ALIGNMENT.yaw_deg:g} deg and moved {SIM_ALIGNMENT.translation} m")
    parser.add_argument("--align-noise-m", type=float, default=0.002, metavar="M",
                        help="with --align: noise per axis on the headset points (default 0.002 m; "
                             "a few cm gets the fit refused)")


def run(args: argparse.Namespace) -> int:
    try:
        ep = parse_endpoint(args.connect, HEADSET_STREAM_PORT)
    except ValueError as exc:
        print(f"comanip headset-sim: --connect: {exc}", file=sys.stderr)
        return 2
    request_port = args.request_port if args.request_port is not None else ep.port + 1
    if request_port > 65535:
        print("comanip headset-sim: --connect: the stream port is 65535, so give --request-port", file=sys.stderr)
        return 2
    if args.rejoin_after is not None and args.drop_after is None:
        print("comanip headset-sim: --rejoin-after needs --drop-after", file=sys.stderr)
        return 2
    if args.fps <= 0:
        print("comanip headset-sim: --fps must be > 0", file=sys.stderr)
        return 2
    if not (args.align_noise_m >= 0 and math.isfinite(args.align_noise_m)):
        print("comanip headset-sim: --align-noise-m must be a number >= 0", file=sys.stderr)
        return 2
    keys = None
    if args.keys is not None:
        from protocols.keys import KeyFileError

        try:
            keys = CurveClientKeys.load(args.keys / f"{args.client_id}.key_secret", args.keys / "server.key")
        except KeyFileError as exc:
            print(f"comanip headset-sim: --keys: {exc}", file=sys.stderr)
            return 2
    try:
        policy: AnswerPolicy = (StdinPolicy() if args.stdin else load_script(args.script) if args.script
                                else ScriptedPolicy(args.seed))
    except ScriptError as exc:
        print(f"comanip headset-sim: --script: {exc}", file=sys.stderr)
        return 2
    try:
        clock = Timebase(args.speed, offset_ns=int(args.clock_offset_ms * 1e6))
    except ValueError as exc:
        print(f"comanip headset-sim: {exc}", file=sys.stderr)
        return 2

    def out(line: str) -> None:
        print(line, flush=True)

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sim = HeadsetSim(ep.host, ep.port, request_port, client_id=args.client_id, keys=keys, clock_ns=clock,
                     policy=policy, out=out)
    sim.connect()
    frame_ms = 1000.0 / args.fps
    started = clock.now_ns() / 1e9
    welcomed_at = dropped_at = None
    aligned = not args.align
    try:
        while not stop.is_set():
            sim.step(frame_ms)
            now = clock.now_ns() / 1e9  # --drop-after, --rejoin-after and --duration are clock seconds
            if args.duration is not None and now - started >= args.duration:
                break
            if sim.welcomed and welcomed_at is None:
                welcomed_at = now
            if sim.welcomed and args.align and sim.alignment_requested:
                sim.alignment_requested = False  # the server has no alignment (it restarted, or ours was lost)
                aligned = False
            if sim.welcomed and not aligned:
                cmo = sim.latest.get("cmo_pose")
                pairs = SIM_ALIGNMENT.pairs(cmo_corners(cmo.message.payload if cmo else None), args.align_noise_m,
                                            random.Random(args.seed))
                aligned = sim.send_alignment(pairs) is not None
                if aligned:
                    out(f"[{sim.client_id}] alignment pairs: the CMO's corners "
                        + ("at its tracked pose" if cmo else "at the origin (no CMO pose received yet)")
                        + f", headset space turned {SIM_ALIGNMENT.yaw_deg:g} deg and moved "
                        f"{SIM_ALIGNMENT.translation} m, noise {args.align_noise_m:g} m")
            if args.drop_after is not None and welcomed_at is not None and dropped_at is None \
                    and now - welcomed_at >= args.drop_after:
                sim.drop()
                dropped_at = now
            if dropped_at is not None and args.rejoin_after is not None and not sim.connected \
                    and now - dropped_at >= args.rejoin_after:
                sim.connect()
            state = sim.latest.get("session_state")
            if args.until_ended and state is not None and state.message.payload["state"] == "ended":
                break
    except KeyboardInterrupt:
        pass
    finally:
        sim.close(goodbye=True)
        out(f"[{sim.client_id}] done: {json.dumps(sim.stats(), sort_keys=True)}")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="headset-sim", description=__doc__.splitlines()[0])
    configure(parser)
    sys.exit(run(parser.parse_args()))
