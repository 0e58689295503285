"""Frame alignment end to end: a headset's alignment_points through the real runner and links.

The runner, its HeadsetLink and GatewayLink run in this process on loopback with the real
`comanip gateway --sim` as a process (its CMO pose is what the headset sees, as the app does); the headset is
`HeadsetSim`, in process or as `comanip headset-sim --align`. No assertion is on a duration.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from experiment_server.console import format_view
from experiment_server.gateway_link import GatewayLink
from experiment_server.participants import new_participant_id
from experiment_server.runner import ALIGNMENT_FILE, NullRecorder, Runner, gateway_tap, headset_tap
from experiment_server.sessions import create_session, open_db, utc_now
from experiment_server.study import load_study
from experiment_server.testing.stack import GatewayProcess
from protocols.codec import check_payload
from protocols.headset_rules import ALIGNMENT_NEEDED
from unity_bridge.config import HeadsetLinkConfig
from unity_bridge.headset_sim import SIM_ALIGNMENT, HeadsetSim, cmo_corners
from unity_bridge.server import HeadsetLink

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"
DEADLINE_S = 60  # a hang fails the test instead of hanging the suite
T = TypeVar("T")


class Tape(NullRecorder):
    """Keeps every (link, direction, type, payload) the runner reports."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, str, str, dict[str, Any]]] = []

    def on_message(self, link, direction, message, peer, **when):  # type: ignore[no-untyped-def]
        self.messages.append((link, direction, message.type, message.payload))


class Bench:
    """One session's runner on real links, a simulated gateway and (optionally) an in-process headset."""

    def __init__(self, data: Path) -> None:
        study = load_study(PAPER).scaled(0.004)
        self.db = open_db(data)
        self.db.bind_study(study.name)
        pid = new_participant_id()
        self.db.add_participant(pid, study.name, utc_now())
        self.opened = create_session(self.db, data, study, pid)
        self.tape = Tape()
        self.link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0), tap=headset_tap(self.tape))
        self.gateway = GatewayProcess(self.link.stream_port, data / "gateway.log")
        gw = GatewayLink("127.0.0.1", self.gateway.command_port, self.gateway.state_port,
                         tap=gateway_tap(self.tape))
        self.runner = Runner(self.opened, self.db, self.link, gw, recorder=self.tape)
        self.runner.begin()
        self.sims: list[HeadsetSim] = []

    @property
    def file(self) -> Path:
        return self.opened.folder / ALIGNMENT_FILE

    def headset(self, client_id: str = "headset-1") -> HeadsetSim:
        sim = HeadsetSim("127.0.0.1", self.link.stream_port, self.link.request_port, client_id=client_id)
        sim.connect()
        self.sims.append(sim)
        self.pump(lambda: sim.welcomed and "cmo_pose" in sim.latest, "welcome and a CMO pose")
        return sim

    def pump(self, cond: Callable[[], T], what: str) -> T:
        end = time.monotonic() + DEADLINE_S
        while time.monotonic() < end:
            self.runner.step(2)
            for sim in self.sims:
                sim.step(0)
            got = cond()
            if got:
                return got
        raise AssertionError(f"timed out waiting for {what}")

    def align(self, sim: HeadsetSim, pairs: list) -> dict[str, Any]:
        """Send pairs, wait for the answer to exactly this request, return its payload."""
        before = len(sim.replies)
        assert sim.send_alignment(pairs) is not None
        reply = self.pump(lambda: next((r for r in sim.replies[before:] if r.type == "alignment_result"
                                        and r.payload["reason"] != ALIGNMENT_NEEDED), None), "alignment_result")
        check_payload("alignment_result", reply.payload)
        return reply.payload

    def events(self, name: str) -> list[dict[str, Any]]:
        rows = self.db.query("SELECT detail FROM events WHERE session_id = ? AND event = ?",
                             (self.opened.session_id, name))
        return [json.loads(r["detail"]) for r in rows]

    def close(self) -> None:
        for sim in self.sims:
            sim.close(goodbye=False)
        self.runner.close()
        self.gateway.stop()
        self.db.close()


@pytest.fixture()
def bench(tmp_path):  # type: ignore[no-untyped-def]
    b = Bench(tmp_path)
    yield b
    b.close()


def corners_seen(sim: HeadsetSim) -> list[tuple[float, float, float]]:
    """The CMO top's corners at its latest tracked pose (what the app's AddAlignmentCorner uses)."""
    return cmo_corners(sim.latest["cmo_pose"].message.payload)


def test_good_points_are_fitted_answered_ok_stored_and_journaled(bench):  # type: ignore[no-untyped-def]
    sim = bench.headset()
    corners = corners_seen(sim)
    # Four corners of the CMO plus the same corners touched lower down (the handles' height):
    # two layers, so the fit sees a 3-D set as a careful operator would collect it.
    points = corners + [(x, y, z - 0.3) for x, y, z in corners]
    pairs = SIM_ALIGNMENT.pairs(points, noise_m=0.002)
    result = bench.align(sim, pairs)

    assert result["ok"], result["reason"]
    assert result["reason"] == ""
    got = Rotation.from_quat([result["rotation"][a] for a in "xyzw"])
    assert math.degrees((got.inv() * Rotation.from_quat(SIM_ALIGNMENT.rotation)).magnitude()) < 0.5
    t = [result["translation"][a] for a in "xyz"]
    np.testing.assert_allclose(t, SIM_ALIGNMENT.translation, atol=0.01)
    assert 0 < result["rms_residual_m"] <= result["max_residual_m"] < 0.02

    stored = json.loads(bench.file.read_text(encoding="utf-8"))
    assert stored["result"] == result
    assert stored["session_id"] == bench.opened.session_id and stored["client_id"] == "headset-1"
    assert stored["n_points"] == len(pairs) == len(stored["residuals_m"])
    assert stored["points"] == sim.sent[max(s for s, m in sim.sent.items() if m.type == "alignment_points")].payload
    m = np.asarray(stored["matrix"])
    for tracking, headset in pairs:  # the stored matrix maps tracking points onto the headset's
        np.testing.assert_allclose(m[:3, :3] @ tracking + m[:3, 3], headset, atol=0.01)
    assert stored["limits"]["max_rms_m"] == bench.runner.alignment_limits.max_rms_m
    assert not list(bench.opened.folder.glob("*.tmp"))  # the atomic write left no temporary behind

    (event,) = bench.events("alignment_stored")
    assert event["file"] == ALIGNMENT_FILE and event["n_points"] == len(pairs)
    assert event["rms_residual_m"] == result["rms_residual_m"] and event["rotation"] == result["rotation"]
    # The recorder saw the request, the reply (through the HeadsetLink tap) and the session event.
    kinds = [(link, d, ty) for link, d, ty, _ in bench.tape.messages]
    assert ("headset", "in", "alignment_points") in kinds
    assert ("headset", "out", "alignment_result") in kinds
    journal = [p for link, _, ty, p in bench.tape.messages if ty == "session_event" and p["event"] == "alignment_stored"]
    assert len(journal) == 1 and journal[0]["detail"]["rms_residual_m"] == result["rms_residual_m"]
    view = bench.runner.view()
    assert view.alignment.startswith("aligned by headset-1")
    assert "frames: aligned by headset-1" in format_view(view)
    assert view.state == "consent"  # the engine's state is untouched


def test_bad_points_are_refused_with_the_reason_and_write_nothing(bench):  # type: ignore[no-untyped-def]
    sim = bench.headset()
    corners = corners_seen(sim)

    noisy = bench.align(sim, SIM_ALIGNMENT.pairs(corners, noise_m=0.05))
    assert not noisy["ok"]
    assert "RMS residual" in noisy["reason"] or "is off by" in noisy["reason"]
    assert noisy["rms_residual_m"] > 0
    assert not bench.file.exists()

    front, back = corners[0], corners[3]  # three points along the CMO's left edge: no rotation about it
    line = [tuple(f + (b - f) * k for f, b in zip(front, back)) for k in (0.0, 0.5, 1.0)]
    collinear = bench.align(sim, SIM_ALIGNMENT.pairs(line))
    assert not collinear["ok"] and "collinear" in collinear["reason"]
    assert not bench.file.exists()
    assert bench.events("alignment_stored") == []
    assert "frames: refused: tracking points are (nearly) collinear" in format_view(bench.runner.view())

    # A good fit is stored; a refused one afterwards leaves it exactly as it was.
    assert bench.align(sim, SIM_ALIGNMENT.pairs(corners, noise_m=0.001))["ok"]
    kept = bench.file.read_bytes()
    far = [(t, (h[0] + 0.5, h[1], h[2])) if i == 0 else (t, h)
           for i, (t, h) in enumerate(SIM_ALIGNMENT.pairs(corners))]  # one corner missed by 50 cm
    assert not bench.align(sim, far)["ok"]
    assert bench.file.read_bytes() == kept
    assert len(bench.events("alignment_stored")) == 1
    answers = [p for _, d, ty, p in bench.tape.messages if d == "out" and ty == "alignment_result"
               and p["reason"] != ALIGNMENT_NEEDED]
    assert len(answers) == 4


def test_a_headset_that_joins_while_no_alignment_is_stored_is_asked_for_one(bench):  # type: ignore[no-untyped-def]
    sim = bench.headset()
    bench.pump(lambda: sim.alignment_requested, "the server's request for an alignment")
    request = next(r for r in sim.replies if r.type == "alignment_result")
    check_payload("alignment_result", request.payload)
    assert request.payload["ok"] is False and request.payload["reason"] == ALIGNMENT_NEEDED
    assert bench.align(sim, SIM_ALIGNMENT.pairs(corners_seen(sim), noise_m=0.001))["ok"]
    # Once one is stored, a headset that rejoins is not asked again.
    sim.alignment_requested = False
    sim.rejoin()
    bench.pump(lambda: sim.welcomed and sim.connections == 2, "the rejoin")
    for _ in range(50):
        bench.runner.step(2)
        sim.step(0)
    assert not sim.alignment_requested


def test_comanip_headset_sim_align_sends_the_known_transform(bench):  # type: ignore[no-untyped-def]
    proc = subprocess.Popen(
        [sys.executable, "-m", "comanip", "headset-sim", "--connect", f"127.0.0.1:{bench.link.stream_port}",
         "--request-port", str(bench.link.request_port), "--align", "--seed", "3"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        bench.pump(lambda: bench.file.exists() or proc.poll() is not None, "alignment.json from headset-sim")
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        # Let the reply reach the simulator before asking it to leave.
        bench.pump(lambda: any(ty == "alignment_result" and p["ok"] for _, d, ty, p in bench.tape.messages
                               if d == "out"), "the reply")
    finally:
        proc.send_signal(signal.SIGTERM)
        end = time.monotonic() + DEADLINE_S
        while proc.poll() is None and time.monotonic() < end:
            bench.runner.step(2)  # keep answering: its goodbye waits for our ack
        out = proc.communicate(timeout=DEADLINE_S)[0]
    assert proc.returncode == 0, out
    assert "sent 4 alignment pairs" in out
    assert "alignment_result" in out and '"ok": true' in out
    stored = json.loads(bench.file.read_text(encoding="utf-8"))
    assert stored["result"]["ok"] and stored["n_points"] == 4 and stored["client_id"] == "headset-sim"
    got = Rotation.from_quat([stored["result"]["rotation"][a] for a in "xyzw"])
    assert math.degrees((got.inv() * Rotation.from_quat(SIM_ALIGNMENT.rotation)).magnitude()) < 1.0


def test_headset_sim_align_options_are_checked(bench):  # type: ignore[no-untyped-def]
    p = subprocess.run([sys.executable, "-m", "comanip", "headset-sim", "--align", "--align-noise-m", "-1"],
                       capture_output=True, text=True, cwd=ROOT, timeout=DEADLINE_S)
    assert p.returncode == 2 and "--align-noise-m must be a number >= 0" in p.stderr
    assert "Traceback" not in p.stderr


def test_the_simulators_corners_and_known_transform_are_what_they_say() -> None:
    pose = {"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "world",
            "pose": {"position": {"x": 1.0, "y": 2.0, "z": 0.9},
                     "orientation": dict(zip("xyzw", Rotation.from_euler("z", 90, degrees=True).as_quat()))}}
    corners = np.asarray(cmo_corners(pose))
    # Turned 90 deg: the front-left corner (+0.685, +0.275) ends up at (-0.275, +0.685) from the centre.
    np.testing.assert_allclose(corners[0], [1.0 - 0.275, 2.0 + 0.685, 0.9], atol=1e-12)
    np.testing.assert_allclose(corners.mean(axis=0), [1.0, 2.0, 0.9], atol=1e-12)
    pairs = SIM_ALIGNMENT.pairs(corners)
    rot = Rotation.from_quat(SIM_ALIGNMENT.rotation)
    for tracking, headset in pairs:
        np.testing.assert_allclose(headset, rot.apply(tracking) + SIM_ALIGNMENT.translation, atol=1e-12)


def test_a_resumed_session_shows_the_alignment_it_stored(bench):  # type: ignore[no-untyped-def]
    sim = bench.headset()
    assert bench.align(sim, SIM_ALIGNMENT.pairs(corners_seen(sim), noise_m=0.001))["ok"]

    def reopened_view() -> str:
        link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0))
        gw = GatewayLink("127.0.0.1", bench.gateway.command_port, bench.gateway.state_port)
        try:
            return Runner(bench.opened, bench.db, link, gw).view().alignment
        finally:
            gw.close("test")
            link.close()

    assert reopened_view().startswith("aligned (stored), RMS ")
    bench.file.write_text("{not json", encoding="utf-8")
    assert reopened_view() == f"{ALIGNMENT_FILE} is unreadable: align again"
