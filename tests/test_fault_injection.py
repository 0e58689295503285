"""The fault-injection suite (experiment_server/testing/fault_injection.py) in `make test`.

One simulated session of the paper's study (its first set: every phase) on the real stack — `comanip
gateway --sim`, `comanip serve` with the shipped operator script, `comanip headset-sim` — on one
simulated clock: the server is killed with SIGKILL 20 times over every phase, the gateway and the
headset simulator 5 times each, and each is started again as the operator would. The session must
end complete and whole (see the tool's checks). `python -m experiment_server.testing.fault_injection
--kills 200` is the soak. No assertion is on a duration.
"""

from __future__ import annotations

from collections import Counter

import pytest

from experiment_server.testing.fault_injection import DEFAULT_SPEED, PHASES, REAPPLIED, plan_faults, run

SPEED = DEFAULT_SPEED  # every bound keeps its value in simulated time
KILLS, GATEWAY_RESTARTS, HEADSET_RESTARTS = 20, 5, 5


def test_the_plan_spreads_the_kills_over_every_phase_and_is_the_same_for_a_seed():
    faults = plan_faults(7, KILLS, GATEWAY_RESTARTS, HEADSET_RESTARTS, 2, SPEED)
    assert faults == plan_faults(7, KILLS, GATEWAY_RESTARTS, HEADSET_RESTARTS, 2, SPEED)
    assert faults != plan_faults(8, KILLS, GATEWAY_RESTARTS, HEADSET_RESTARTS, 2, SPEED)
    kinds = Counter(f.kind for f in faults)
    assert kinds == {"server": KILLS, "gateway": GATEWAY_RESTARTS, "headset": HEADSET_RESTARTS}
    per_phase = Counter(f.phase for f in faults if f.kind == "server")
    assert set(per_phase) == set(PHASES) and set(per_phase.values()) == {KILLS // len(PHASES)}
    for i, f in enumerate(faults):
        if f.phase == "paused":  # right after a server kill where the condition is then re-applied
            assert faults[i - 1].kind == "server" and faults[i - 1].phase in (*REAPPLIED, "paused")
    order = [f.set_index for f in faults if f.set_index is not None]
    assert order == sorted(order)  # in the order of the procedure, set by set


def test_a_fault_waits_for_its_phase_and_knows_when_the_session_is_past_it():
    from experiment_server.testing.fault_injection import Fault, _in_phase, _past

    pause = Fault("server", "task_pause", 0, 0.1, 3)  # the pause before the 4th task of set 1, or a later one
    at = {"status": "running", "state": "task_pause", "paused": False, "set_index": 0, "task_index": 1,
          "running": False, "steps": 9}
    assert not _in_phase(at, pause) and not _past(at, pause, 2)
    assert _in_phase({**at, "task_index": 5}, pause)
    assert not _past({**at, "state": "task_go", "task_index": 5}, pause, 2)  # the pause comes again
    assert _past({**at, "state": "support_return", "task_index": 7}, pause, 2)
    assert _past({**at, "state": "applying_condition", "set_index": 1, "task_index": None}, pause, 2)
    assert not _in_phase({**at, "task_index": 5, "paused": True}, pause)  # a paused countdown is another phase
    consent = Fault("server", "consent", None, 0.1)
    assert _past({**at, "state": "pre_survey", "set_index": None}, consent, 2)
    post = Fault("server", "post_survey", None, 0.1)
    assert not _past({**at, "state": "tlx", "set_index": 1}, post, 2) and _past({**at, "status": "completed"}, post, 2)


@pytest.mark.timeout(3600)  # a hang guard for the run as a whole; each of its waits has its own
def test_every_fault_leaves_a_way_forward(tmp_path):
    lines: list[str] = []
    outcome = run(KILLS, GATEWAY_RESTARTS, HEADSET_RESTARTS, speed=SPEED, seed=3, work=tmp_path, out=lines.append)
    log = "\n".join(lines)
    assert outcome.ok, log
    hit = Counter(k.split(":")[0] for k in outcome.phases_hit.elements())
    assert hit["gateway"] + sum(1 for m in outcome.missed if "gateway" in m) == GATEWAY_RESTARTS, log
    assert hit["headset"] + sum(1 for m in outcome.missed if "headset" in m) == HEADSET_RESTARTS, log
    server_phases = {k.split(":", 1)[1] for k in outcome.phases_hit if k.startswith("server:")}
    assert set(PHASES) <= server_phases, log  # every phase was hit by at least one server kill
