"""The code's defaults and the paper's study file say the same thing (one source for each number).

The standalone simulation, the co-simulation and the unit tests fall back on the code's defaults;
the study sessions use studies/paper.yaml. When they drift, simulated results stop describing the
study (the deadband once was 0.08 m in the code and 0.05 m in the study).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from experiment_server.study import load_study
from gateway.config import Condition, PlantParams
from gateway.loop import condition_from_message
from gateway.sim.episode import EpisodeConfig

PAPER = Path(__file__).resolve().parents[1] / "studies" / "paper.yaml"


@pytest.fixture(scope="module")
def study():
    return load_study(PAPER)


def test_the_default_condition_is_the_papers_setting_b(study) -> None:
    name, condition = condition_from_message(study.condition("B").to_payload())
    assert name == "B"
    # every field the study sets; the others (the yaw term) are not in the study file
    default = Condition()
    for f in ("stiffness", "reference_point", "k_p", "delta_db", "deadband_shape", "v_max"):
        assert getattr(condition, f) == getattr(default, f), f"Condition().{f} differs from paper.yaml's condition B"
    assert condition == dataclasses.replace(default)


def test_the_simulated_cmo_starts_at_the_studys_workspace_centre(study) -> None:
    x, y, yaw = PlantParams().cmo_start
    assert (x, y) == (study.origin_x, study.origin_y)
    assert yaw == pytest.approx(math.radians(study.origin_yaw_deg))


def test_the_co_simulation_completes_a_task_by_the_studys_rule(study) -> None:
    cfg = EpisodeConfig()
    assert cfg.completion_tol_m == study.completion.position_tolerance_m
    assert cfg.completion_yaw_tol == pytest.approx(math.radians(study.completion.yaw_tolerance_deg))
    assert cfg.dwell_s == study.dwell_s
    assert cfg.pause_s == study.pause_s
