"""Simulated people: the population's draws, the leader's path habits, the plant's direction effects.

Pure: no sockets, no clock. The fit itself (`python -m comanip.calibrate`) is a benchmark-sized
run; its output file is checked here for what it must hold, and `comanip simulate` end to end in
tests/test_simulate.py.
"""

from __future__ import annotations

import dataclasses
import math
import statistics

import numpy as np
import pytest

from gateway.config import STIFFNESS_PRESETS, ConfigError, LeaderParams, MracGains, PlantParams
from gateway.kinematics.frames import Pose, Twist2D
from gateway.sim.leader import LeaderPhase, SimulatedLeader
from gateway.sim.plant import PlanarPlant
from gateway.sim.population import DEFAULT_POPULATION, FREE_PARAMETERS, Population, load_population, save_population

MEDIUM = STIFFNESS_PRESETS["medium"]
Q_REST = MracGains().q_ref


def test_people_differ_and_the_draws_follow_the_stated_distributions() -> None:
    pop = Population(pace_sd=0.3, reaction_between_sd_s=0.05, wobble=0.2, split_diagonal=0.3)
    rng = np.random.default_rng(1)
    people = [pop.person(rng) for _ in range(4000)]
    pace = [p.duration_base_s / pop.duration_base_s for p in people]
    assert all(p.duration_per_m_s / pop.duration_per_m_s == pytest.approx(f) for p, f in zip(people, pace, strict=True))
    assert statistics.median(pace) == pytest.approx(1.0, abs=0.03)  # log-normal around the population value
    assert statistics.stdev(math.log(f) for f in pace) == pytest.approx(0.3, rel=0.05)
    assert statistics.mean(p.reaction_s[0] for p in people) == pytest.approx(pop.reaction_mean_s, abs=0.005)
    assert statistics.mean(p.split_diagonal for p in people) == pytest.approx(0.3, abs=0.02)
    assert all(0.0 <= p.split_diagonal <= 1.0 and p.wobble >= 0.0 for p in people)
    assert len({p.k_hand for p in people}) == len(people)  # everyone grips differently
    # the same seed, the same people
    again = [pop.person(np.random.default_rng(1)) for _ in range(1)]
    assert again[0] == people[0]


def test_the_population_file_round_trips_and_bad_values_are_named(tmp_path) -> None:
    pop = Population(k_y_scale=1.4, bellows_bias=0.1, provenance={"fitted": "by a test"})
    path = tmp_path / "pop.yaml"
    save_population(pop, path, "a test")
    back = load_population(path)
    assert back == pop and back.provenance == {"fitted": "by a test"}
    path.write_text("values: {pace_sd: -1}\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="pace_sd must be >= 0"):
        load_population(path)
    path.write_text("values: {walking_speed: 1}\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"unknown field\(s\) \['walking_speed'\]"):
        load_population(path)


def test_the_shipped_population_is_fitted_and_says_how() -> None:
    pop = load_population(DEFAULT_POPULATION)
    prov = pop.provenance
    assert "python -m comanip.calibrate" in prov["fitted"]
    assert set(prov["residuals"]) == set(prov["target_values"])
    assert set(FREE_PARAMETERS) <= {f.name for f in dataclasses.fields(Population)}


def _walk(params: LeaderParams, goal: tuple[float, float], seed: int) -> np.ndarray:
    """The leader's planned point, read back through a CMO that follows it exactly (no robot)."""
    leader = SimulatedLeader(params, np.random.default_rng(seed))
    cx = cy = 0.0
    path = []
    dt = 0.01
    for i in range(1, 1500):
        action = leader.step(Pose.from_xy_yaw(*goal, 0.0), Pose.from_xy_yaw(cx, cy, 0.0), (0.0, 0.0, 0.0),
                             round(i * dt * 1e9), dt)
        # a stiff, light object: the CMO moves by the force over a large stiffness each step
        cx, cy = cx + action.force[0] / params.k_hand, cy + action.force[1] / params.k_hand
        path.append((cx, cy))
        if action.phase is LeaderPhase.HOLDING:
            break
    return np.array(path)


def test_a_person_who_splits_diagonals_goes_x_first_then_y() -> None:
    base = LeaderParams(noise_n=0.0, duration_sd=0.0, reaction_s=(0.3, 0.0), force_max=1e6)
    split = _walk(dataclasses.replace(base, split_diagonal=1.0), (1.0, 1.0), 0)
    straight = _walk(base, (1.0, 1.0), 0)
    # half-way through x, the splitter has hardly left y = 0; the straight walker is on the diagonal
    at = lambda p: p[np.argmin(abs(p[:, 0] - 0.5))]  # noqa: E731
    assert abs(at(split)[1]) < 0.05 and at(straight)[1] == pytest.approx(0.5, abs=0.05)
    length = lambda p: float(np.sum(np.hypot(*np.diff(p, axis=0).T)))  # noqa: E731
    assert length(split) == pytest.approx(2.0, rel=0.05) and length(straight) == pytest.approx(math.sqrt(2), rel=0.05)


def test_wobble_bows_a_straight_path_sideways() -> None:
    base = LeaderParams(noise_n=0.0, duration_sd=0.0, reaction_s=(0.3, 0.0), force_max=1e6)
    bows = [float(np.max(abs(_walk(dataclasses.replace(base, wobble=0.2), (1.0, 0.0), seed)[:, 1])))
            for seed in range(40)]
    assert max(bows) > 0.1 and statistics.mean(bows) == pytest.approx(0.2 * math.sqrt(2 / math.pi), rel=0.3)
    assert float(np.max(abs(_walk(base, (1.0, 0.0), 0)[:, 1]))) < 1e-6  # no wobble: a straight line


def _displacement(params: PlantParams, force: tuple[float, float]) -> tuple[float, float]:
    plant = PlanarPlant(params, MEDIUM, Q_REST, base_pose=Pose.identity())
    for _ in range(1600):  # 8 s of a steady push with the base held still
        st = plant.step(Twist2D(), force, 0.0, 0.005)
    return st.arm_displacement[0], st.arm_displacement[1]


def test_the_arm_is_stiffer_sideways_and_when_pushed_toward_the_base() -> None:
    plain = PlantParams()
    y_plain = _displacement(plain, (0.0, 9.0))[1]
    y_stiff = _displacement(dataclasses.replace(plain, k_y_scale=1.5), (0.0, 9.0))[1]
    assert y_stiff == pytest.approx(y_plain / 1.5, rel=0.02)
    biased = dataclasses.replace(plain, bellows_bias=0.25)
    pulled, pushed = _displacement(biased, (18.0, 0.0))[0], _displacement(biased, (-18.0, 0.0))[0]
    assert pulled == pytest.approx(18.0 / MEDIUM.k_xy[0], rel=0.01)
    assert pushed == pytest.approx(-18.0 / (MEDIUM.k_xy[0] * 1.25), rel=0.01)
