"""A synthetic study in the session folder format, for tests and bench/analyze.py.

Trajectories come from numpy, not the robot simulation: after "go" the CMO waits a reaction
time, then follows a minimum-jerk profile to the goal with a sideways bulge (and, in some
diagonal tasks, the x-then-y decomposition the paper describes), stops near the goal, dwells
for the completion rule, and rests during the 5 s pause. Poses are sampled at `rate_hz` with
a little timing jitter, a few dropped samples and tracker noise, and written as JSON
envelopes on /cmo_pose into a zstd-chunked MCAP, the layout docs/analysis.md specifies.
Poses are recorded from 2 s before the first go of a set to the end of its last pause; the
breaks between sets (support replaced, TLX) have none, which keeps the files small.

Three conditions: "B" (the paper's consistent parameters, the sets that count for the
analysis), "A" (slower) and "C" (faster), so that comparisons have something to find.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis import data
from analysis.session_writer import PoseMcapWriter, write_csv
from experiment_server import tlx
from task_sets.sampling import sample_valid_set
from task_sets.spec import default_spec

NS = 1_000_000_000
PAUSE_S = 5.0
DWELL_S = 0.5
SET_BREAK_S = 90.0
PREROLL_S = 2.0
CMO_HEIGHT_M = 0.9

# condition -> (time factor, counts for the analysis)
CONDITIONS: dict[str, tuple[float, bool]] = {"B": (1.0, True), "A": (1.2, False), "C": (0.85, False)}
# mean movement time (s) by task kind, roughly the paper's HSR completion times minus reaction and dwell
MOVE_S = {"x": 4.0, "y": 5.0, "xy": 5.8}

SEMANTIC_ITEMS: tuple[tuple[str, str, str], ...] = (
    ("trustworthy", "Untrustworthy", "Trustworthy"),
    ("safe", "Dangerous", "Safe"),
    ("reliable", "Unreliable", "Reliable"),
    ("careful", "Careless", "Careful"),
    ("experienced", "Inexperienced", "Experienced"),
    ("qualified", "Unqualified", "Qualified"),
    ("skilled", "Unskilled", "Skilled"),
    ("competent", "Incompetent", "Competent"),
    ("intelligent", "Unintelligent", "Intelligent"),
    ("expert", "Inexpert", "Expert"),
)
# (item, asked before too, mean answer after)
LIKERT_ITEMS: tuple[tuple[str, bool, float], ...] = (
    ("rely", False, 3.6),
    ("smooth", False, 2.7),
    ("move_as_wanted", False, 2.5),
    ("slower_than_wanted", False, 3.6),
    ("strength", True, 4.7),
)
LIKERT_ANCHORS = ("Not at all", "Very")


@dataclass(frozen=True)
class SyntheticStudy:
    """What to generate. Defaults are the paper's size except the participant count."""

    participants: int = 3
    sets: int = 16
    analysis_sets: int = 6  # sets per participant under condition "B"
    rate_hz: float = 120.0
    seed: int = 7
    abort_probability: float = 0.02
    noise_m: float = 0.0002
    drop_probability: float = 0.005

    def __post_init__(self) -> None:
        if self.participants < 1 or self.sets < 1 or not 0 <= self.analysis_sets <= self.sets:
            raise ValueError("need >= 1 participant, >= 1 set and 0 <= analysis_sets <= sets")
        if self.rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")


def _kind(task: str) -> str:
    return "xy" if task.startswith("t_xy") else task[2]


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


class _SessionWriter:
    """Builds one session: poses into the MCAP as it goes (with tracker noise), rows kept for the tables."""

    def __init__(self, path: Path, study: SyntheticStudy, rng: np.random.Generator) -> None:
        self.study = study
        self.rng = rng
        self.path = path
        self.mcap = PoseMcapWriter(path / data.SESSION_MCAP, "comanip analysis.synthetic", z_m=CMO_HEIGHT_M)
        self.t_ns = 1_000 * NS  # server monotonic clock at the first go
        self.x = self.y = self.yaw = 0.0

    def event(self, t_ns: int, name: str, detail: dict) -> None:
        self.mcap.event(t_ns, name, detail)

    def poses(self, t_s: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, t0_ns: int) -> None:
        """Write poses sampled at t_s (s after t0_ns), with jitter, drops and noise."""
        st = self.study
        keep = self.rng.random(len(t_s)) >= st.drop_probability
        jitter = self.rng.uniform(-0.001, 0.001, len(t_s))
        ts = t0_ns + np.round((t_s + jitter) * NS).astype(np.int64)
        xn = x + self.rng.normal(0, st.noise_m, len(t_s))
        yn = y + self.rng.normal(0, st.noise_m, len(t_s))
        self.mcap.poses(ts[keep].tolist(), xn[keep].tolist(), yn[keep].tolist(), yaw[keep].tolist())

    def close(self) -> None:
        self.mcap.close()


def _move(
    sw: _SessionWriter, task: str, goal: tuple[float, float], factor: float, abort: bool, preroll_s: float
) -> tuple[int, int, float, float]:
    """One attempt from the current pose: returns (go_ns, end_ns, end x, end y); end is completion or abort.

    Poses start preroll_s before go (the CMO at rest), so the first task of a set has samples before its go.
    """
    st, rng = sw.study, sw.rng
    dt = 1.0 / st.rate_hz
    x0, y0 = sw.x, sw.y
    gx, gy = goal[0] + rng.normal(0, 0.015), goal[1] + rng.normal(0, 0.015)
    react = rng.uniform(0.3, 0.8)
    move = MOVE_S[_kind(task)] * factor * float(rng.lognormal(0.0, 0.25))
    total = react + move + DWELL_S
    end = react + move * rng.uniform(0.3, 0.7) if abort else total
    t = np.arange(-preroll_s, end + PAUSE_S, dt)
    tau = np.clip((t - react) / move, 0.0, 1.0)
    dx, dy = gx - x0, gy - y0
    if _kind(task) == "xy" and rng.random() < 0.3:
        # x first, then y: the decomposition participants used when the base stuttered on diagonals
        sx = _min_jerk(np.clip(2 * tau, 0, 1))
        sy = _min_jerk(np.clip(2 * tau - 1, 0, 1))
        px, py = x0 + dx * sx, y0 + dy * sy
    else:
        s = _min_jerk(tau)
        length = math.hypot(dx, dy)
        nx, ny = -dy / length, dx / length
        bulge = rng.normal(0.0, 0.12) * np.sin(math.pi * s)
        px, py = x0 + dx * s + nx * bulge, y0 + dy * s + ny * bulge
    if abort:
        stop = t > end
        px[stop], py[stop] = px[~stop][-1], py[~stop][-1]
    yaw = sw.yaw + 0.03 * np.sin(2 * math.pi * t / max(move, 1.0)) * (tau > 0)
    go = sw.t_ns
    sw.poses(t, px, py, yaw, go)
    end_ns = go + round(end * NS)
    sw.x, sw.y, sw.yaw = float(px[-1]), float(py[-1]), float(yaw[-1])
    sw.t_ns = go + round((end + PAUSE_S) * NS)
    return go, end_ns, sw.x, sw.y


def _tlx_row(rng: np.random.Generator, factor: float, weights: dict[str, int]) -> dict[str, int]:
    base = {"mental": 35, "physical": 40, "temporal": 45, "performance": 30, "effort": 50, "frustration": 30}
    return {k: int(np.clip(5 * round((v * factor + rng.normal(0, 12)) / 5), 0, 100)) for k, v in base.items()}


def _participant_weights(rng: np.random.Generator) -> dict[str, int]:
    """Weights from 15 picks of a participant with a private preference plus noise."""
    pref = dict(zip(tlx.SUBSCALES, rng.normal(0, 1, len(tlx.SUBSCALES)), strict=True))
    picks = []
    for a, b in tlx.PAIRS:
        p_a = 1 / (1 + math.exp(pref[b] - pref[a]))
        picks.append((a, b, a if rng.random() < p_a else b))
    return tlx.weights_from_choices(picks)


def write_session(root: Path, study: SyntheticStudy, index: int) -> Path:
    """Generate participant `index`'s session folder under root; returns the folder."""
    rng = np.random.default_rng([study.seed, index])
    participant = f"P{rng.integers(16**6):06x}"
    session = f"{participant}-S1"
    folder = root / session
    (folder / "tables").mkdir(parents=True, exist_ok=True)
    spec = default_spec()
    moves = {t.name: (float(t.dx), float(t.dy)) for t in spec.tasks}
    labels = ["B"] * study.analysis_sets + [("A", "C")[i % 2] for i in range(study.sets - study.analysis_sets)]
    conditions = [labels[i] for i in rng.permutation(study.sets)]
    skill = float(rng.lognormal(0.0, 0.15))  # a participant-level speed factor
    weights = _participant_weights(rng)
    trials: list[dict] = []
    tlx_rows: list[dict] = []
    plan_sets: list[dict] = []
    sw = _SessionWriter(folder, study, rng)
    try:
        for set_index, cond in enumerate(conditions):
            factor, counts = CONDITIONS[cond]
            tasks = sample_valid_set(spec, rng)
            plan_sets.append({"set_index": set_index, "condition": cond, "counts_for_analysis": counts, "tasks": list(tasks)})
            sx, sy = 0.0, 0.0  # planned start of the next task: the previous goal
            for task in tasks:
                goal = (sx + moves[task][0], sy + moves[task][1])
                attempt = 1
                while True:
                    abort = bool(rng.random() < study.abort_probability)
                    first = not trials or trials[-1]["set_index"] != set_index
                    go, end, _, _ = _move(sw, task, goal, factor * skill, abort, PREROLL_S if first else 0.0)
                    sw.event(go, "trial_started", {"set_index": set_index, "task": task, "attempt": attempt})
                    sw.event(end, "trial_aborted" if abort else "trial_completed", {"set_index": set_index, "attempt": attempt})
                    trials.append({
                        "participant_id": participant, "session_id": session, "set_index": set_index,
                        "condition": cond, "counts_for_analysis": str(counts).lower(), "task": task,
                        "attempt": attempt, "status": "aborted" if abort else "completed", "go_ns": go,
                        "completed_ns": "" if abort else end, "goal_x": goal[0], "goal_y": goal[1], "goal_yaw": 0.0,
                        "start_x": sx, "start_y": sy,
                    })  # fmt: skip
                    if not abort:
                        break
                    attempt += 1
                sx, sy = goal
            ratings = _tlx_row(rng, factor, weights)
            scored = tlx.score(ratings, weights)
            tlx_rows.append({
                "participant_id": participant, "session_id": session, "set_index": set_index, "condition": cond,
                **ratings, "weighted": "true", "weights": json.dumps(weights), "raw_score": f"{scored.raw:.2f}",
                "weighted_score": f"{scored.weighted:.2f}",
            })  # fmt: skip
            sw.t_ns += round(SET_BREAK_S * NS)
    finally:
        sw.close()
    survey: list[dict] = []
    for item, low, high in SEMANTIC_ITEMS:
        pre = int(np.clip(round(rng.normal(4.1, 1.0)), 1, 7))
        post = int(np.clip(round(pre + rng.normal(0.4, 1.2)), 1, 7))
        for q, v in (("pre", pre), ("post", post)):
            survey.append({"participant_id": participant, "session_id": session, "questionnaire": q,
                           "item_id": item, "scale": "semantic_differential_7", "value": v,
                           "anchor_low": low, "anchor_high": high})  # fmt: skip
    for item, asked_pre, mean_post in LIKERT_ITEMS:
        answers = [("post", mean_post)] + ([("pre", mean_post - 0.9)] if asked_pre else [])
        for q, m in answers:
            survey.append({"participant_id": participant, "session_id": session, "questionnaire": q,
                           "item_id": item, "scale": "likert_5", "value": int(np.clip(round(rng.normal(m, 0.9)), 1, 5)),
                           "anchor_low": LIKERT_ANCHORS[0], "anchor_high": LIKERT_ANCHORS[1]})  # fmt: skip
    write_csv(folder / data.TRIALS_CSV, data.TRIAL_COLUMNS, trials)
    write_csv(folder / data.TLX_CSV, data.TLX_COLUMNS, tlx_rows)
    write_csv(folder / data.SURVEY_CSV, data.SURVEY_COLUMNS, survey)
    plan = {"participant_id": participant, "session_id": session, "seed": [study.seed, index], "sets": plan_sets}
    (folder / data.PLAN_JSON).write_text(json.dumps(plan, indent=1), encoding="utf-8")
    manifest = {"session_id": session, "participant_id": participant, "generator": "analysis.synthetic",
                "study": {k: getattr(study, k) for k in study.__dataclass_fields__}}  # fmt: skip
    (folder / data.MANIFEST_JSON).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return folder


def write_study(root: str | Path, study: SyntheticStudy = SyntheticStudy()) -> list[Path]:
    """Generate every participant's session folder under root."""
    out = Path(root)
    out.mkdir(parents=True, exist_ok=True)
    return [write_session(out, study, i) for i in range(study.participants)]
