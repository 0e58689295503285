"""The headset link through real sockets on 127.0.0.1: HeadsetLink (server) <-> HeadsetSim.

Every wait is on an event with a generous timeout; no test asserts how long anything took.
"""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq

from comanip.cli import main as comanip_main
from protocols.codec import MAX_MESSAGE_BYTES, PROTOCOL_VERSION, Encoder, Message, check_payload
from protocols.keys import KeyFileError, create_keypair, load_public_key, load_secret_certificate
from protocols.poses import pose_in_frame
from protocols.schema import message_types
from protocols.transport import (REQUEST_OPTIONS, TRANSPORT_MAX_BYTES, CurveClientKeys, connect_url,
                                 curve_required, make_socket)
from unity_bridge.config import ConfigError, HeadsetLinkConfig
from unity_bridge.headset_sim import HeadsetSim, ScriptedPolicy, StdinPolicy, load_script
from unity_bridge.server import (NOT_WELCOMED, ClockEstimated, HeadsetConnected, HeadsetDropped, HeadsetLink,
                                 HeadsetRefused, HeadsetRejoined, HeadsetRequest, reply_types, request_types,
                                 stream_types)

HOST = "127.0.0.1"
WAIT_S = 20.0  # generous: the machine is shared; nothing here is a timing assertion
ROOT = Path(__file__).resolve().parents[1]


def example(type_name: str) -> dict:
    return json.loads(json.dumps(message_types()[type_name].examples[0]))


def goal(x: float, y: float, task: str = "t_x+", index: int = 0) -> dict:
    return {"goal": pose_in_frame(x, y), "task": task, "set_index": 0, "task_index": index, "attempt": 0}


class Pump:
    """Drives the link and the simulators in one thread and records the link's events."""

    def __init__(self, link: HeadsetLink, *sims: HeadsetSim) -> None:
        self.link = link
        self.sims = list(sims)
        self.events: list = []

    def until(self, cond, what: str, timeout: float = WAIT_S, step_sims: bool = True):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.events += self.link.poll(2)
            if step_sims:
                for s in self.sims:
                    s.step(2)
            result = cond()
            if result:
                return result
        raise AssertionError(f"gave up waiting for {what}; link events so far: {self.events}")

    def event(self, kind, client_id: str, **fields):
        def find():
            for ev in self.events:
                if isinstance(ev, kind) and ev.client_id == client_id and \
                        all(getattr(ev, k) == v for k, v in fields.items()):
                    return ev
            return None
        return self.until(find, f"{kind.__name__}({client_id}, {fields})")


@pytest.fixture
def link():
    lk = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0))
    yield lk
    lk.close()


def make_sim(link: HeadsetLink, client_id: str = "headset-1", **kw) -> HeadsetSim:
    sim = HeadsetSim(HOST, link.stream_port, link.request_port, client_id=client_id, **kw)
    sim.connect()
    return sim


@pytest.fixture
def sim(link):
    s = make_sim(link)
    yield s
    s.close(goodbye=False)


def raw_dealer(ctx: zmq.Context, link: HeadsetLink) -> zmq.Socket:
    d = make_socket(ctx, zmq.DEALER, REQUEST_OPTIONS)
    d.connect(connect_url(HOST, link.request_port))
    return d


def recv_json(sock: zmq.Socket, pump: Pump) -> dict:
    return json.loads(pump.until(lambda: sock.poll(0) and sock.recv(), "a reply on the raw socket"))


# ---------------------------------------------------------------------------- round trips

def test_every_headset_message_type_round_trips(link, sim):
    pump = Pump(link, sim)
    covered: set[str] = set()
    pump.event(HeadsetConnected, "headset-1")
    pump.until(lambda: sim.welcomed, "welcome")
    assert sim.welcome.payload["accepted"] and sim.welcome.payload["version"] == PROTOCOL_VERSION
    covered |= {"hello", "welcome"}

    # Server-initiated clock burst: clock_ping -> clock_pong, estimate published as clock_offset.
    est = pump.event(ClockEstimated, "headset-1")
    offset = pump.until(lambda: sim.latest.get("clock_offset"), "clock_offset on the stream")
    assert offset.message.payload == {"peer": "headset-1", "offset_ns": est.estimate.offset_ns,
                                      "delay_ns": est.estimate.delay_ns, "samples": est.estimate.samples}
    assert sim.pings_answered >= 1
    covered |= {"clock_ping", "clock_pong", "clock_offset"}

    # Client-initiated ping is answered at once.
    ping = sim.ping_server(ping_id=41)
    pong, _ = pump.until(lambda: next((p for p in sim.pongs if p[0].payload["ping_id"] == 41), None), "clock_pong")
    assert pong.payload["t1_ns"] == ping.payload["t1_ns"] and pong.payload["t3_ns"] >= pong.payload["t2_ns"]

    # App heartbeats are acked.
    pump.until(lambda: any(a.payload["ack_type"] == "heartbeat" and a.payload["ok"] for a in sim.acks.values()),
               "an acked heartbeat")
    covered |= {"heartbeat", "ack"}

    # Every stream topic arrives intact (the prompts are then answered by the sim's policy).
    sent = {t: link.publish(t, example(t)) for t in sorted(stream_types() - {"clock_offset"})}
    pump.until(lambda: all(sim.latest.get(t) and sim.latest[t].message.seq == m.seq for t, m in sent.items()),
               "every stream topic")
    for t, m in sent.items():
        assert sim.latest[t].message.payload == m.payload
    covered |= set(sent)

    # Answers reach the session as HeadsetRequest; the session acks them.
    for answer in ("tlx_answer", "survey_answer"):
        req = pump.until(lambda: next((e for e in pump.events if isinstance(e, HeadsetRequest)
                                       and e.message.type == answer), None), answer)
        check_payload(answer, req.message.payload)
        assert link.ack("headset-1", req.message, ok=True)
        ack = pump.until(lambda: sim.acks.get(req.message.seq), f"ack of {answer}")
        assert ack.payload == {"ack_seq": req.message.seq, "ack_type": answer, "ok": True, "reason": ""}
        covered.add(answer)
    # An accepted answer retires the cached prompt: a late joiner is not asked again.
    assert link.latest("tlx_prompt") is None and link.latest("survey_prompt") is None

    # A request with an answer of its own.
    points = sim.send("alignment_points", example("alignment_points"))
    req = pump.until(lambda: next((e for e in pump.events if isinstance(e, HeadsetRequest)
                                   and e.message.type == "alignment_points"), None), "alignment_points")
    assert req.message.seq == points.seq and req.message.payload == points.payload
    assert link.reply("headset-1", "alignment_result", example("alignment_result"))
    reply = pump.until(lambda: next((r for r in sim.replies if r.type == "alignment_result"), None), "alignment_result")
    assert reply.payload == example("alignment_result")
    covered |= {"alignment_points", "alignment_result"}

    # goodbye: acked, and the headset is reported gone on purpose.
    bye = sim.send("goodbye", {"client_id": "headset-1", "reason": "test over"})
    pump.until(lambda: bye.seq in sim.acks, "ack of goodbye")
    pump.event(HeadsetDropped, "headset-1", reason="goodbye")
    covered.add("goodbye")

    assert covered == stream_types() | request_types() | reply_types()
    assert link.stats().rejected == {} and sim.stats()["rejected"] == {}


def test_two_headsets_share_the_stream_and_have_their_own_requests(link):
    a, b = make_sim(link, "headset-1"), make_sim(link, "headset-2")
    try:
        pump = Pump(link, a, b)
        pump.event(HeadsetConnected, "headset-1")
        pump.event(HeadsetConnected, "headset-2")
        m = link.publish("task_goal", goal(1.0, 0.0))
        pump.until(lambda: all(s.latest.get("task_goal") and s.latest["task_goal"].message.seq == m.seq
                               for s in (a, b)), "goal at both headsets")
        assert {c.client_id for c in link.clients() if c.live} == {"headset-1", "headset-2"}
        assert link.reply("headset-2", "alignment_result", example("alignment_result"))
        pump.until(lambda: b.replies, "reply at headset-2")
        assert a.replies == []
    finally:
        a.close(goodbye=False)
        b.close(goodbye=False)


# ---------------------------------------------------------------------------- bad frames

def test_bad_frames_are_rejected_and_counted_while_the_link_keeps_working(link, sim):
    pump = Pump(link, sim)
    pump.event(HeadsetConnected, "headset-1")
    enc = Encoder()
    hb = json.loads(enc.encode("heartbeat", {"client_id": "raw", "status": "ok"}))
    wire = {
        "malformed": [b"{not json", json.dumps({**hb, "seq": -1}).encode(), b'{"a": NaN}', b"[" * 5000],
        "wrong_version": [json.dumps({**hb, "version": PROTOCOL_VERSION + 1}).encode()],
        "oversized": [json.dumps({**hb, "payload": {"pad": "x" * (MAX_MESSAGE_BYTES + 10)}}).encode()],
        "unknown_type": [json.dumps({**hb, "type": "teleport"}).encode()],
        "unexpected_type": [enc.encode("gateway_state", example("gateway_state"))],
        "invalid_payload": [json.dumps({**hb, "payload": {"client_id": "raw"}}).encode()],
    }
    assert all(MAX_MESSAGE_BYTES < len(f) < TRANSPORT_MAX_BYTES for f in wire["oversized"])
    ctx = zmq.Context()
    raw = raw_dealer(ctx, link)
    try:
        for frames in wire.values():
            for f in frames:
                raw.send(f)
        raw.send_multipart([b"two", b"frames"])
        expected = {reason: len(frames) for reason, frames in wire.items()}
        expected["malformed"] += 1
        pump.until(lambda: link.stats().rejected == expected, f"rejections {expected}")
        # Still working: a new goal reaches the headset, its heartbeats are acked, it stayed connected.
        m = link.publish("task_goal", goal(0.0, 1.0))
        pump.until(lambda: sim.latest.get("task_goal") and sim.latest["task_goal"].message.seq == m.seq, "new goal")
        acked = len(sim.acks)
        pump.until(lambda: len(sim.acks) > acked, "another heartbeat ack")
        assert link.is_live("headset-1")
        assert not any(isinstance(e, HeadsetDropped) for e in pump.events)

        # Beyond the transport guard the sender loses its connection; nobody else notices.
        raw.send(b"x" * (TRANSPORT_MAX_BYTES + 1))
        m = link.publish("task_goal", goal(0.5, 0.5))
        pump.until(lambda: sim.latest["task_goal"].message.seq == m.seq, "goal after the guard tripped")
        assert link.is_live("headset-1")
    finally:
        raw.close(0)
        ctx.term()


def test_requests_before_hello_are_refused_and_other_versions_get_a_reasoned_refusal(link):
    pump = Pump(link)
    ctx = zmq.Context()
    raw = raw_dealer(ctx, link)
    try:
        enc = Encoder()
        raw.send(enc.encode("heartbeat", {"client_id": "headset-9", "status": "ok"}))
        ack = recv_json(raw, pump)
        assert ack["type"] == "ack" and ack["payload"]["ok"] is False and ack["payload"]["reason"] == NOT_WELCOMED

        hello = {"client_id": "headset-9", "role": "headset", "min_version": PROTOCOL_VERSION + 1,
                 "max_version": PROTOCOL_VERSION + 2, "software": "future 9.0"}
        raw.send(enc.encode("hello", hello))
        welcome = recv_json(raw, pump)
        assert welcome["type"] == "welcome" and welcome["payload"]["accepted"] is False
        assert "no common protocol version" in welcome["payload"]["reason"]
        pump.event(HeadsetRefused, "headset-9")

        # The same hello in a future envelope version still gets an answer instead of silence.
        future = json.loads(enc.encode("hello", hello))
        raw.send(json.dumps({**future, "version": PROTOCOL_VERSION + 1}).encode())
        welcome = recv_json(raw, pump)
        assert welcome["payload"]["accepted"] is False
        assert not any(isinstance(e, HeadsetConnected) for e in pump.events)
        assert link.stats().rejected == {"wrong_version": 1}
    finally:
        raw.close(0)
        ctx.term()


# ---------------------------------------------------------------------------- late join, drop, rejoin

def test_late_joiner_gets_the_current_state_at_once():
    # The link's clock stands still here, so no refresh (below) can add a copy: the cache alone delivers.
    frozen = time.monotonic_ns()
    with HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0), clock_ns=lambda: frozen) as link:
        _late_joiner_gets_the_current_state(link)


def _late_joiner_gets_the_current_state(link: HeadsetLink) -> None:
    state = example("session_state")
    link.publish("session_state", state)
    link.publish("task_goal", goal(1.0, 0.0, index=0))
    current = link.publish("task_goal", goal(1.0, -1.0, "t_y-", index=1))
    pose = link.publish("cmo_pose", pose_in_frame(0.3, 0.1, 0.9, yaw=0.2))
    link.publish("ui_prompt", {"kind": "go", "text": "Go", "timer_s": 0.0, "countdown_s": None})
    link.poll(0)
    late = make_sim(link, "headset-late")
    try:
        pump = Pump(link, late)
        # Nothing is published from here on: the cache alone must deliver.
        pump.until(lambda: {"session_state", "task_goal", "cmo_pose", "ui_prompt"} <= set(late.latest),
                   "cached topics at the late joiner")
        assert late.latest["task_goal"].message.payload == current.payload
        assert late.latest["task_goal"].message.seq == current.seq
        assert late.latest["cmo_pose"].message.payload == pose.payload
        assert late.latest["session_state"].message.payload == state
        assert late.stream_counts["task_goal"] == 1  # only the current goal, not the history
        assert link.stats().lvc_replays >= 4
    finally:
        late.close(goodbye=False)


def test_a_cached_message_the_stream_has_not_carried_for_a_second_is_sent_again():
    # A publisher drops frames at its high-water mark when a subscriber is starved (a busy PC): a
    # one-time message (a prompt, a state change) must not be lost for good. The link's clock is
    # stepped by hand: the refresh is due on it, not on the wall.
    now = [time.monotonic_ns()]
    ctx = zmq.Context.instance()
    with HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0), clock_ns=lambda: now[0]) as link:
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(connect_url(HOST, link.stream_port))
        try:
            pump = Pump(link)

            def received() -> list[tuple[str, int]]:
                got = []
                while sub.poll(0):
                    topic, data = sub.recv_multipart()
                    got.append((topic.decode(), json.loads(data)["seq"]))
                return got

            link.publish("cmo_pose", pose_in_frame(0.3, 0.1, 0.9, yaw=0.2))
            pump.until(lambda: link.stats().lvc_replays or received(), "the subscriber to join")
            state = link.publish("session_state", example("session_state"))
            seen: list[tuple[str, int]] = []
            pump.until(lambda: seen.extend(received()) or ("session_state", state.seq) in seen, "the state")
            before = link.stats().lvc_replays
            # 0.99 s of a pose stream: nothing is due yet. Nine poses, not a 100 Hz stream's 99: all
            # of them and the refresh fit under the stream's SNDHWM (16) however late libzmq's I/O
            # thread sends them on a busy machine, so the refresh itself cannot be dropped here.
            for _ in range(9):
                now[0] += 110_000_000
                link.publish("cmo_pose", pose_in_frame(0.3, 0.1, 0.9, yaw=0.2))
                link.poll(0)
            after_loop = received()
            assert [m for m in after_loop if m[0] == "session_state"] == [] and link.stats().lvc_replays == before
            now[0] += 10_000_000  # 1 s since the state was sent
            link.poll(0)
            again: list[tuple[str, int]] = []
            pump.until(lambda: again.extend(received()) or ("session_state", state.seq) in again, "the state again")
            assert [m for m in again if m[0] == "session_state"] == [("session_state", state.seq)]  # same seq
            poses = [seq for topic, seq in after_loop + again if topic == "cmo_pose"]
            assert len(poses) == len(set(poses))  # it streams, so it is never due: no pose came twice
            assert link.stats().lvc_replays == before + 1
        finally:
            sub.close(0)


def test_dropped_headset_is_detected_and_a_rejoin_restores_it(link, sim):
    pump = Pump(link, sim)
    pump.event(HeadsetConnected, "headset-1")
    sim.drop()
    pump.event(HeadsetDropped, "headset-1", reason="disconnected")
    assert not link.is_live("headset-1")
    newer = link.publish("task_goal", goal(-1.0, 1.0, "t_xy-+", index=4))  # published while it is away
    sim.rejoin()
    pump.event(HeadsetRejoined, "headset-1")
    pump.until(lambda: sim.latest.get("task_goal") and sim.latest["task_goal"].message.seq == newer.seq,
               "current goal after rejoin")
    assert link.is_live("headset-1")


def test_hello_on_a_new_connection_reports_the_old_one_dropped_first(link, sim):
    pump = Pump(link, sim)
    pump.event(HeadsetConnected, "headset-1")
    again = make_sim(link, "headset-1")  # the app restarted faster than its old connection died
    try:
        pump.sims = [again]
        pump.event(HeadsetRejoined, "headset-1")
        kinds = [(type(e).__name__, getattr(e, "reason", None)) for e in pump.events
                 if not isinstance(e, ClockEstimated)]
        assert kinds == [("HeadsetConnected", None), ("HeadsetDropped", "reconnected"), ("HeadsetRejoined", None)]
        pump.until(lambda: again.welcomed, "welcome on the new connection")
    finally:
        again.close(goodbye=False)


def test_hello_again_on_the_same_connection_after_speaking_is_a_rejoin_and_a_retry_is_not(link):
    """A headset that gave the link up (the server was silent) says hello on its old connection:
    the session must hear HeadsetRejoined to send it again what is pending. A hello repeated
    before the headset said anything else is a retry of the welcome, not a rejoin."""
    ctx = zmq.Context()
    dealer = raw_dealer(ctx, link)
    enc = Encoder()
    pump = Pump(link)
    hello = {"client_id": "headset-raw", "role": "headset", "min_version": PROTOCOL_VERSION,
             "max_version": PROTOCOL_VERSION, "software": "test"}

    def welcome() -> dict:
        while True:
            reply = recv_json(dealer, pump)
            if reply["type"] == "welcome":
                return reply

    try:
        dealer.send(enc.encode("hello", hello))
        dealer.send(enc.encode("hello", hello))  # retry: nothing said since
        assert welcome()["payload"]["accepted"] and welcome()["payload"]["accepted"]
        pump.until(lambda: link.is_live("headset-raw"), "welcomed")
        assert [type(e).__name__ for e in pump.events if not isinstance(e, ClockEstimated)] == ["HeadsetConnected"]
        for _ in range(3):
            dealer.send(enc.encode("heartbeat", {"client_id": "headset-raw", "status": "ok"}))
            dealer.send(enc.encode("hello", hello))
            assert welcome()["payload"]["accepted"]
        pump.until(lambda: sum(isinstance(e, HeadsetRejoined) for e in pump.events) == 3, "three rejoins")
        kinds = [(type(e).__name__, getattr(e, "reason", None)) for e in pump.events
                 if isinstance(e, (HeadsetConnected, HeadsetDropped, HeadsetRejoined))]
        assert kinds == [("HeadsetConnected", None)] + [("HeadsetDropped", "hello_again"), ("HeadsetRejoined", None)] * 3
        assert link.is_live("headset-raw")
    finally:
        dealer.close(0)
        ctx.term()


def test_silent_app_is_dropped_by_heartbeat_timeout_and_comes_back_by_itself(link, sim):
    pump = Pump(link, sim)
    pump.event(HeadsetConnected, "headset-1")
    # The sim's sockets stay open (libzmq keeps answering ZMTP pings), but the app stops:
    # only the application heartbeat can tell.
    pump.until(lambda: any(isinstance(e, HeadsetDropped) for e in pump.events), "heartbeat timeout",
               step_sims=False)
    assert pump.event(HeadsetDropped, "headset-1").reason == "heartbeat_timeout"
    # It resumes: its next heartbeat is refused as not welcomed, so it says hello again.
    pump.event(HeadsetRejoined, "headset-1")
    assert link.is_live("headset-1")


def _spawn_sim(link: HeadsetLink, client_id: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "comanip", "headset-sim", "--connect",
                             f"{HOST}:{link.stream_port}", "--request-port", str(link.request_port),
                             "--client-id", client_id], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env, cwd=ROOT)


def test_headset_sim_process_killed_with_sigkill_is_dropped_and_a_new_one_rejoins(link):
    pump = Pump(link)
    link.publish("task_goal", goal(1.0, 1.0, "t_xy++"))
    procs = [_spawn_sim(link, "headset-proc")]
    try:
        pump.event(HeadsetConnected, "headset-proc")
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(timeout=WAIT_S)
        pump.event(HeadsetDropped, "headset-proc", reason="disconnected")
        procs.append(_spawn_sim(link, "headset-proc"))
        pump.event(HeadsetRejoined, "headset-proc")
        procs[1].send_signal(signal.SIGTERM)  # a clean exit says goodbye
        pump.event(HeadsetDropped, "headset-proc", reason="goodbye")
        out, err = procs[1].communicate(timeout=WAIT_S)
        assert procs[1].returncode == 0, err.decode()
        text = out.decode()
        assert "welcomed by experiment-server" in text and "task_goal" in text and "t_xy++" in text
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


# ---------------------------------------------------------------------------- CURVE

@pytest.fixture
def keys(tmp_path):
    create_keypair(tmp_path, "server")
    create_keypair(tmp_path / "clients", "headset-1")
    create_keypair(tmp_path / "strangers", "headset-x")
    return tmp_path


def test_curve_known_key_connects_and_unknown_key_is_refused_and_logged(keys, caplog):
    caplog.set_level(logging.WARNING, logger="comanip.unity_bridge")
    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0, curve="on", keys_dir=keys))
    known = make_sim(link, "headset-1", keys=CurveClientKeys.load(keys / "clients/headset-1.key_secret",
                                                                  keys / "server.key"))
    stranger_keys = CurveClientKeys.load(keys / "strangers/headset-x.key_secret", keys / "server.key")
    stranger = make_sim(link, "headset-x", keys=stranger_keys)
    try:
        assert link.curve
        pump = Pump(link, known, stranger)
        pump.event(HeadsetConnected, "headset-1")
        m = link.publish("task_goal", goal(1.0, 0.0))
        pump.until(lambda: known.latest.get("task_goal") and known.latest["task_goal"].message.seq == m.seq,
                   "goal over CURVE")
        pump.until(lambda: link.stats().curve_refused >= 2, "both of the stranger's sockets refused")
        assert not stranger.welcomed and stranger.latest == {}
        assert not any(getattr(e, "client_id", None) == "headset-x" for e in pump.events)
        z85 = stranger_keys.public.decode()
        assert any(z85 in r.getMessage() and "refused" in r.getMessage() for r in caplog.records)
    finally:
        known.close(goodbye=False)
        stranger.close(goodbye=False)
        link.close()


def test_curve_is_on_by_default_off_loopback_and_needs_keys():
    assert curve_required("127.0.0.1", "auto") is False
    assert curve_required("192.168.1.20", "auto") is True
    assert curve_required("0.0.0.0", "auto") is True
    assert curve_required("127.0.0.1", "on") is True
    assert curve_required("10.0.0.2", "off") is False
    with pytest.raises(ConfigError, match="CURVE is required"):
        HeadsetLinkConfig(host="0.0.0.0").server_keys()


def test_config_errors_name_the_source_and_field():
    with pytest.raises(ConfigError, match=r"study.yaml: headset: stream_port: .*70000"):
        HeadsetLinkConfig.from_mapping({"stream_port": 70000}, "study.yaml: headset")
    with pytest.raises(ConfigError, match="unknown field.*colour"):
        HeadsetLinkConfig.from_mapping({"colour": "red"}, "x")
    with pytest.raises(ConfigError, match="heartbeat_timeout_ms"):
        HeadsetLinkConfig(heartbeat_interval_ms=500, heartbeat_timeout_ms=400)
    cfg = HeadsetLinkConfig.from_mapping({"host": "127.0.0.1", "stream_port": 0, "request_port": 0,
                                          "keys_dir": "keys", "curve": "off"})
    assert cfg.keys_dir == Path("keys") and cfg.server_keys() is None


# ---------------------------------------------------------------------------- clock sync

@pytest.mark.parametrize("offset_ns", [123_456_789, -2_500_000_000])
def test_clock_estimate_is_within_half_the_round_trip_of_the_true_offset(offset_ns):
    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0, clock_sync_burst=6))
    base = 10_000_000_000  # keep the fake clock positive for negative offsets
    sim = make_sim(link, "headset-1", clock_ns=lambda: time.monotonic_ns() + base + offset_ns)
    try:
        pump = Pump(link, sim)
        est = pump.event(ClockEstimated, "headset-1").estimate
        # offset error = (d_out - d_back) / 2, so |error| <= delay / 2 whatever the load.
        assert abs(est.offset_ns - (base + offset_ns)) <= est.delay_ns // 2 + 1
        assert est.samples == 6
        logged = pump.until(lambda: sim.latest.get("clock_offset"), "clock_offset")
        assert logged.message.payload["offset_ns"] == est.offset_ns
    finally:
        sim.close(goodbye=False)
        link.close()


# ---------------------------------------------------------------------------- tap, policy, CLIs

def test_tap_records_both_directions():
    seen: list[tuple[str, str, Message]] = []
    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0),
                       tap=lambda d, peer, m: seen.append((d, peer, m)))
    sim = make_sim(link)
    try:
        pump = Pump(link, sim)
        pump.event(HeadsetConnected, "headset-1")
        link.publish("task_goal", goal(1, 0))
        kinds = {(d, m.type) for d, _, m in seen}
        assert {("in", "hello"), ("out", "welcome"), ("out", "task_goal")} <= kinds
    finally:
        sim.close(goodbye=False)
        link.close()


def test_scripted_policy_is_deterministic_and_valid():
    prompt = Message("tlx_prompt", 1, 0, 0, {**example("tlx_prompt"), "weighted": True,
                                             "pairs": [["mental", "physical"], ["effort", "frustration"]]})
    a = ScriptedPolicy(7).answer(prompt, 0)
    b = ScriptedPolicy(7).answer(prompt, 10**12)
    assert a == b and a != ScriptedPolicy(8).answer(prompt, 0)
    check_payload("tlx_answer", a)
    assert a["pairwise_choices"][0] in ("mental", "physical")
    survey = Message("survey_prompt", 1, 0, 0, example("survey_prompt"))
    check_payload("survey_answer", ScriptedPolicy(3).answer(survey, 0))
    delayed = ScriptedPolicy(1, answer_delay_s=2.0)
    assert delayed.answer(survey, 0) is None and delayed.answer(survey, 2_000_000_001) is not None


def test_answer_script_fixes_answers_and_bad_scripts_name_the_field(tmp_path, capsys):
    good = tmp_path / "answers.yaml"
    good.write_text("seed: 4\ntlx:\n  '*': {mental: 40, physical: 70, temporal: 35, performance: 20, "
                    "effort: 60, frustration: 15}\nsurvey:\n  pre: {trustworthy: 6}\n")
    policy = load_script(good)
    tlx = policy.answer(Message("tlx_prompt", 1, 0, 0, example("tlx_prompt")), 0)
    assert tlx["ratings"]["physical"] == 70
    assert policy.answer(Message("survey_prompt", 1, 0, 0, example("survey_prompt")), 0)["answers"] == {"trustworthy": 6}
    by_set = tmp_path / "by-set.yaml"  # live prompt ids count the prompts shown: a script names the set
    by_set.write_text("tlx:\n  set-0: {mental: 5, physical: 10, temporal: 15, performance: 20, effort: 25, "
                      "frustration: 30}\n")
    prompt = example("tlx_prompt")
    assert load_script(by_set).answer(Message("tlx_prompt", 1, 0, 0, prompt), 0)["ratings"]["frustration"] == 30
    other = load_script(by_set).answer(Message("tlx_prompt", 1, 0, 0, {**prompt, "set_index": 1}), 0)
    assert other["ratings"] != {"mental": 5, "physical": 10, "temporal": 15, "performance": 20, "effort": 25,
                                "frustration": 30}
    bad = tmp_path / "bad.yaml"
    bad.write_text("tlx:\n  tlx-0: {mental: 33, physical: 70, temporal: 35, performance: 20, effort: 60, frustration: 15}\n")
    assert comanip_main(["headset-sim", "--script", str(bad), "--duration", "0"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "tlx.tlx-0.mental" in err and "Traceback" not in err


def test_keys_cli_writes_a_pair_and_refuses_to_overwrite(tmp_path, capsys):
    assert comanip_main(["keys", "headset-1", "--dir", str(tmp_path / "clients")]) == 0
    public, secret = tmp_path / "clients/headset-1.key", tmp_path / "clients/headset-1.key_secret"
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    pub, sec = load_secret_certificate(secret)
    assert load_public_key(public) == pub and len(pub) == 40 and len(sec) == 40
    assert pub.decode() in capsys.readouterr().out
    assert comanip_main(["keys", "headset-1", "--dir", str(tmp_path / "clients")]) == 2
    assert "already exists" in capsys.readouterr().err
    with pytest.raises(KeyFileError, match="no secret key"):
        load_secret_certificate(public)
    assert comanip_main(["keys", "../escape", "--dir", str(tmp_path)]) == 2


def test_publish_refuses_a_topic_that_is_not_on_the_stream(link):
    with pytest.raises(ValueError, match="not a headset stream topic"):
        link.publish("gateway_state", example("gateway_state"))
    with pytest.raises(ValueError, match="not sent to a headset"):
        link.reply("headset-1", "tlx_answer", example("tlx_answer"))
    assert not link.ack("nobody", Message("tlx_answer", 1, 3, 0, example("tlx_answer")), ok=True)
    assert link.stats().send_failures == {"not_connected": 1}


def test_stdin_policy_asks_until_each_value_is_valid():
    lines = io.StringIO("\n".join(["55", "seven", "40", "35", "101", "20", "25", "60", "15", "2", "1"]) + "\n")
    printed: list[str] = []
    policy = StdinPolicy(lines, out=printed.append)
    prompt = Message("tlx_prompt", 1, 0, 0, {**example("tlx_prompt"), "weighted": True,
                                             "pairs": [["mental", "physical"], ["effort", "frustration"]]})
    end = time.monotonic() + WAIT_S
    answer = None
    while answer is None and time.monotonic() < end:
        answer = policy.answer(prompt, 0)
        time.sleep(0.005)
    assert answer is not None, printed
    check_payload("tlx_answer", answer)
    assert answer["ratings"] == {"mental": 55, "physical": 40, "temporal": 35, "performance": 20,
                                 "effort": 25, "frustration": 60}
    assert answer["pairwise_choices"] == ["physical", "effort"]
    assert sum("is not one of" in line for line in printed) == 3  # 'seven', '101' and pair answer '15' re-asked
    assert policy.refused(prompt, "out of range") is True


def test_headset_sim_cli_with_keys_drops_and_rejoins_by_itself(keys, tmp_path):
    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0, curve="on", keys_dir=keys))
    client_dir = tmp_path / "on-the-headset"
    client_dir.mkdir()
    shutil.copy(keys / "clients/headset-1.key_secret", client_dir)
    shutil.copy(keys / "server.key", client_dir)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "comanip", "headset-sim", "--connect",
                             f"tcp://{HOST}:{link.stream_port}", "--request-port", str(link.request_port),
                             "--client-id", "headset-1", "--keys", str(client_dir),
                             "--drop-after", "0.3", "--rejoin-after", "0.3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT)
    try:
        pump = Pump(link)
        pump.event(HeadsetConnected, "headset-1")
        # "reconnected" when the new hello lands in the same poll round as the old connection's end.
        assert pump.event(HeadsetDropped, "headset-1").reason in ("disconnected", "reconnected")
        pump.event(HeadsetRejoined, "headset-1")
        proc.send_signal(signal.SIGTERM)
        pump.event(HeadsetDropped, "headset-1", reason="goodbye")
        out, err = proc.communicate(timeout=WAIT_S)
        assert proc.returncode == 0, err.decode()
        assert "(CURVE)" in out.decode() and link.stats().curve_refused == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        link.close()


def test_headset_sim_cli_rejects_bad_arguments_without_a_traceback(tmp_path, capsys):
    assert comanip_main(["headset-sim", "--rejoin-after", "1"]) == 2
    assert "--rejoin-after needs --drop-after" in capsys.readouterr().err
    assert comanip_main(["headset-sim", "--keys", str(tmp_path), "--duration", "0"]) == 2
    err = capsys.readouterr().err
    assert "headset-sim.key_secret" in err and "does not exist" in err and "Traceback" not in err
    assert comanip_main(["headset-sim", "--connect", "host:notaport"]) == 2
