"""The ODrive frames the gateway puts on the bus, pinned for one short deterministic unpaced run.

The run: the real loop and drivers on the lockstep simulated robot (seed 0, simulated clock),
the scripted operator setting a condition, settling and freezing MRAC, zeroing, arming and
starting task t_x+ so the base drives. Every host command frame (node, command, data bytes),
tick by tick, is hashed in windows of 100 ticks; the digests below were recorded from the
gateway before its tick was optimised, so a speed-up that changes a single byte on the bus
(a rounding, an order of frames, a missing watchdog feed) fails here and names the first
window that differs.

A deliberate change of what the gateway sends (or of the simulated world it closes the loop
around) changes these digests: regenerate them with
``.venv/bin/python tests/test_gateway_frames.py`` and say why in the commit.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.drivers.config import load_hardware_config  # noqa: E402
from gateway.loop import GatewayLoop, LoopConfig, SimClock, TickResult, run  # noqa: E402
from gateway.sim.backend import build_sim  # noqa: E402
from gateway.sim.operator import OperatorPlan, SimOperator, parse_tasks  # noqa: E402

SIM_SECONDS = 5.0
WINDOW = 100
CONDITION = {"name": "pin", "stiffness_preset": "medium", "reference_point": "cmo_centre", "k_p": 1.0,
             "deadband_shape": "rectangular", "deadband_m": 0.05, "v_max_mps": 0.5}

# (ticks in the window, frames in the window, sha256 of the window's frames); recorded from the
# gateway at 48892ee (before the tick was optimised).
EXPECTED: list[tuple[int, int, str]] = [
    (100, 1040, '00a4af90588c7914a7f8b8f1d03a28e569055ed9fae4a9a172ddd7d9e504a90c'),
    (100, 800, 'b72d18470f5a0b3c24df6c67744acc82e4cbcd31e0568b96a7de4f4c738d063f'),
    (100, 1144, '0135b4ac151cbee4c15391d44e4d56bed70e87a673589906a6f0c6197c9e3d97'),
    (100, 800, '6e2fac473b74380b5ffdf0142c48eceaadd2a383cb5963e11fc5de7a63fb133b'),
    (100, 800, '6e2fac473b74380b5ffdf0142c48eceaadd2a383cb5963e11fc5de7a63fb133b'),
    (100, 800, 'cc724003c62eeb7d1588ba09e56be960fb024ef018ad1a3b87cea6da68f8af53'),
    (100, 800, '0007155e44870270a6243f26f8b04e8a0070bde9d8e33f60de2dd3a60ced09e3'),
    (100, 800, 'f010542844c211ac8be132bcfaf238b5958a7f8ea6eac0b751f867bc0d9c4d72'),
    (100, 800, 'fc30eaaf0383c7e37d97daa3e23d9313e56929b9c6050e74fd144b07fe0779e2'),
    (62, 496, '7ab895c14144908f4558d6d24cb9842650a6a661bb948b21d93393a37963c513'),
]


def frames_by_window() -> tuple[list[tuple[int, int, str]], int, int]:
    """(per-window digests, ticks that drove the base, frames in all) of the pinned run."""
    hw = load_hardware_config()
    clock = SimClock()
    cfg = LoopConfig(swerve=hw.swerve)
    holder: dict[str, SimOperator] = {}
    devices, wiring, world = build_sim(hw, cfg, clock, goal_source=lambda t: holder["op"].goal(t), seed=0,
                                       capture_can=True)
    loop = GatewayLoop(devices, wiring, cfg)
    op = SimOperator(loop, world, OperatorPlan(condition=CONDITION, tasks=parse_tasks(["t_x+"])))
    holder["op"] = op
    world.on_step.append(op)
    assert world.capture is not None
    capture = world.capture
    pending: list[bytes] = [b"connect"]
    windows: list[tuple[int, int, str]] = []
    state = {"ticks": 0, "frames": 0, "digest": hashlib.sha256(), "driving": 0, "total": 0}

    def listener(r: TickResult) -> None:
        frames = capture.drain()
        h = state["digest"]
        for chunk in pending:
            h.update(chunk)
        pending.clear()
        h.update(b"tick")
        for f in frames:
            h.update(bytes((f.node_id, f.cmd, len(f.data))) + f.data)
        state["ticks"] += 1
        state["frames"] += len(frames)
        state["total"] += len(frames)
        state["driving"] += r.decision.base_may_move and r.decision.command.twist.speed() > 0.0
        if state["ticks"] == WINDOW:
            windows.append((state["ticks"], state["frames"], h.hexdigest()))
            state.update(ticks=0, frames=0, digest=hashlib.sha256())

    loop.listeners.append(listener)
    try:
        loop.connect()
        run(loop, clock, world=world, duration_s=SIM_SECONDS)
    finally:
        loop.close()
        world.close()
    assert op.failed is None, op.failed
    if state["ticks"]:
        windows.append((state["ticks"], state["frames"], state["digest"].hexdigest()))
    return windows, state["driving"], state["total"]


def test_the_gateway_sends_the_pinned_frames() -> None:
    windows, driving, total = frames_by_window()
    assert driving > 100, "the pinned run must drive the base, or it pins only the stopped case"
    assert total > 1000
    for i, (got, want) in enumerate(zip(windows, EXPECTED, strict=False)):
        assert got == want, f"window {i} (ticks {i * WINDOW}..{(i + 1) * WINDOW - 1}) differs: {got} != {want}"
    assert len(windows) == len(EXPECTED)


if __name__ == "__main__":
    got, driving_ticks, n = frames_by_window()
    print(f"# {len(got)} windows, {n} frames, {driving_ticks} ticks driving the base")
    print("EXPECTED: list[tuple[int, int, str]] = [")
    for row in got:
        print(f"    {row!r},")
    print("]")
