"""`comanip simulate`: simulated participants through a study file, before anyone is in the room.

Each participant is drawn from the population (gateway/sim/population.yaml: pace, reaction
time, grip, path wobble, diagonal splitting), gets the plan the server would give them
(`experiment_server.plan.make_plan`: the same sets, conditions, task orders and goals), and does
every set on the co-simulation (`gateway.sim.episode.CoSimulation`: the displacement controller,
the swerve modules with the chosen wheel strategy, the plant and the simulated leader, stepped at
the gateway's 200 Hz; no sockets, no drivers). A task is timed by the study's completion rule
(`experiment_server.completion`, the code the server runs), with the study's pause between tasks;
each set starts with the CMO at the workspace centre. The result is one ordinary session folder
per participant (tables/trials.csv, session.mcap with /cmo_pose at 100 Hz, plan.json,
manifest.json) that `comanip analyze` reads, and simulation.md beside them: our numbers next to
the paper's HSR table.

`--wheels better` and `--deadband circular` run the same people on other settings; their
condition names get the variant appended ("B+better+circular"), so `comanip analyze` can compare
two runs' folders with `--compare B B+better+circular`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis import data as adata
from analysis.paper import compare_with_paper
from analysis.report import trial_result
from analysis.session_writer import PoseMcapWriter, write_csv
from analysis.tables import TrialResult
from experiment_server.completion import CompletionDetector, GoalPose
from experiment_server.participants import new_participant_id
from experiment_server.plan import make_plan
from experiment_server.recording.manifest import file_sha256
from experiment_server.study import Study, StudyError, load_study
from gateway.config import ConfigError, DeadbandShape, PlantParams, SwerveGeometry, WrapStrategy
from gateway.kinematics.frames import Pose
from gateway.loop import condition_from_message
from gateway.sim.episode import CoSimulation
from gateway.sim.population import DEFAULT_POPULATION, Population, load_population

__all__ = ["SimOptions", "configure", "main", "run", "simulate", "simulate_participant"]

NS = 1_000_000_000
DT = 0.005  # the gateway's control period
POSE_EVERY = 2  # steps per recorded pose: 100 Hz, the rate the gateway's state stream has
SETTLE_S = 1.0  # at rest before a set's first go (the support just removed)
PREROLL_S = 2.0  # poses recorded before a set's first go
TIMEOUT_S = 120.0  # a task not completed by then is recorded as aborted
WHEELS = {"paper": WrapStrategy.REORIENT, "better": WrapStrategy.BETTER}


@dataclass(frozen=True)
class SimOptions:
    study: Path
    participants: int
    out: Path
    seed: int = 0
    wheels: str = "paper"  # the paper's start-stop reorientation, or the better strategy
    deadband: str | None = None  # None: the study's; else every condition's shape
    analysis_sets_only: bool = False  # only the sets the study marks for the analysis
    max_sets: int | None = None  # at most this many sets per participant (the fit's rounds)
    population: Path = DEFAULT_POPULATION
    jobs: int = 0  # 0: one per CPU

    @property
    def variant(self) -> str:
        parts = ([] if self.wheels == "paper" else [self.wheels]) + ([self.deadband] if self.deadband else [])
        return "+".join(parts)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--study", type=Path, required=True, help="the study file (e.g. studies/paper.yaml)")
    parser.add_argument("--participants", type=int, required=True, metavar="N", help="how many simulated people")
    parser.add_argument("--out", type=Path, required=True, help="folder for the session folders and simulation.md")
    parser.add_argument("--seed", type=int, default=0, help="draws the people and their noise (default 0)")
    parser.add_argument("--wheels", choices=sorted(WHEELS), default="paper",
                        help="paper: the start-stop reorientation the paper describes (default); better: the "
                             "shipped strategy")  # fmt: skip
    parser.add_argument("--deadband", choices=[s.value for s in DeadbandShape], default=None,
                        help="every condition's deadband shape (default: the study's)")
    parser.add_argument("--analysis-sets-only", action="store_true",
                        help="run only the sets the study marks for the analysis (the paper's 6 of 16)")
    parser.add_argument("--population", type=Path, default=DEFAULT_POPULATION,
                        help="the people's distributions (default: the fitted gateway/sim/population.yaml)")
    parser.add_argument("--jobs", type=int, default=0, help="processes (default: one per CPU)")


def run(args: argparse.Namespace) -> int:
    opts = SimOptions(study=args.study, participants=args.participants, out=args.out, seed=args.seed,
                      wheels=args.wheels, deadband=args.deadband, analysis_sets_only=args.analysis_sets_only,
                      population=args.population, jobs=args.jobs)
    if opts.participants < 1:
        print("comanip simulate: --participants must be >= 1", file=sys.stderr)
        return 2
    try:
        study = load_study(opts.study)
        population = load_population(opts.population)
    except (StudyError, ConfigError) as exc:
        print(f"comanip simulate: {exc}", file=sys.stderr)
        return 2
    folders, results = simulate(opts, study, population, progress=lambda s: print(s, flush=True))
    report = opts.out / "simulation.md"
    report.write_text(report_text(opts, study, population, results), encoding="utf-8")
    print(report.read_text(encoding="utf-8"))
    print(f"{len(folders)} session folder(s) in {opts.out.resolve()}; the comparison with the paper: "
          f"{report.resolve()}; analyse them with: comanip analyze {opts.out} --out ANALYSIS_DIR")
    return 0


def simulate(opts: SimOptions, study: Study, population: Population,
             progress: Callable[[str], None] | None = None) -> tuple[list[Path], list[TrialResult]]:
    """Every participant's session folder (in parallel), and their trials' metrics as the analysis computes them."""
    opts.out.mkdir(parents=True, exist_ok=True)
    jobs = opts.jobs or os.cpu_count() or 1
    work = [(opts, study, population, i) for i in range(opts.participants)]
    folders: list[Path] = []
    if jobs == 1 or opts.participants == 1:
        for w in work:
            folders.append(simulate_participant(*w))
            if progress:
                progress(f"simulated {folders[-1].name} ({len(folders)}/{opts.participants})")
    else:
        with ProcessPoolExecutor(max_workers=min(jobs, opts.participants)) as pool:
            for folder in pool.map(_simulate_star, work):
                folders.append(folder)
                if progress:
                    progress(f"simulated {folder.name} ({len(folders)}/{opts.participants})")
    results: list[TrialResult] = []
    for folder in folders:
        session = adata.load_session(folder)
        results += [trial_result(tr, 0.0)[0] for tr in session.trials]
    return folders, results


def _simulate_star(args: tuple[SimOptions, Study, Population, int]) -> Path:
    return simulate_participant(*args)


def simulate_participant(opts: SimOptions, study: Study, population: Population, index: int) -> Path:
    """One simulated participant's whole session (their plan, set by set) as a session folder."""
    rng = np.random.default_rng([opts.seed, index])
    participant = new_participant_id(lambda alphabet: alphabet[int(rng.integers(len(alphabet)))])
    session_id = f"S-SIM-{index + 1:03d}"
    plan = make_plan(study, participant, index)
    person = population.person(rng)
    origin = (study.origin_x, study.origin_y, math.radians(study.origin_yaw_deg))
    plant = population.plant(PlantParams(cmo_start=origin))
    swerve = dataclasses.replace(SwerveGeometry(), strategy=WHEELS[opts.wheels])
    folder = opts.out / session_id
    (folder / "tables").mkdir(parents=True, exist_ok=True)
    mcap = PoseMcapWriter(folder / adata.SESSION_MCAP, "comanip simulate", z_m=study.goal_z_m)
    rule = study.completion
    trials: list[dict[str, object]] = []
    t_ns = 1_000 * NS
    sets = [s for s in plan.sets if s.counts_for_analysis or not opts.analysis_sets_only][:opts.max_sets]
    try:
        for s in sets:
            _, condition = condition_from_message(study.condition(s.condition).to_payload())
            if opts.deadband:
                condition = dataclasses.replace(condition, deadband_shape=DeadbandShape(opts.deadband))
            label = s.condition + (f"+{opts.variant}" if opts.variant else "")
            sim = CoSimulation(condition, int(rng.integers(2**31)), plant_params=plant, leader_params=person,
                               swerve=swerve)
            rec = _Recorder(mcap, t_ns)
            for _ in range(round(SETTLE_S / DT)):
                rec.step(sim, None)
            start = origin[:2]
            for task in s.tasks:
                goal_pose = Pose.from_xy_yaw(task.goal.x, task.goal.y, task.goal.yaw, z=study.goal_z_m)
                detector = CompletionDetector(GoalPose(task.goal.x, task.goal.y, task.goal.yaw),
                                              position_tolerance_m=rule.position_tolerance_m,
                                              yaw_tolerance_rad=math.radians(rule.yaw_tolerance_deg),
                                              dwell_ns=int(study.dwell_s * NS))
                go_ns = rec.t_ns
                mcap.event(go_ns, "trial_started", {"set_index": s.set_index, "task": task.task, "attempt": 1,
                                                    "goal": [task.goal.x, task.goal.y, task.goal.yaw]})
                done = None
                while done is None and rec.t_ns - go_ns < TIMEOUT_S * NS:
                    x, y, yaw = rec.step(sim, goal_pose)
                    done = detector.update(rec.t_ns, x, y, yaw)
                status = "completed" if done is not None else "aborted"
                mcap.event(rec.t_ns, f"trial_{status}", {"set_index": s.set_index, "task": task.task, "attempt": 1})
                trials.append({
                    "participant_id": participant, "session_id": session_id, "set_index": s.set_index,
                    "condition": label, "counts_for_analysis": str(s.counts_for_analysis).lower(), "task": task.task,
                    "attempt": 1, "status": status, "go_ns": go_ns, "completed_ns": done.entered_ns if done else "",
                    "goal_x": task.goal.x, "goal_y": task.goal.y, "goal_yaw": task.goal.yaw,
                    "start_x": start[0], "start_y": start[1],
                })  # fmt: skip
                start = (task.goal.x, task.goal.y)
                for _ in range(round(study.pause_s / DT)):  # the goal stays shown through the pause
                    rec.step(sim, goal_pose)
            rec.flush()
            t_ns = rec.t_ns + 60 * NS  # the support goes back, the TLX: no poses meanwhile
    finally:
        mcap.close()
    write_csv(folder / adata.TRIALS_CSV, adata.TRIAL_COLUMNS, trials)
    write_csv(folder / adata.TLX_CSV, adata.TLX_COLUMNS, [])  # simulated people answer no questionnaires
    write_csv(folder / adata.SURVEY_CSV, adata.SURVEY_COLUMNS, [])
    (folder / adata.PLAN_JSON).write_text(json.dumps(plan.to_dict(), indent=1), encoding="utf-8")
    manifest = {
        "session_id": session_id, "participant_id": participant, "generator": "comanip simulate",
        "study": {"file": opts.study.name, "sha256": file_sha256(opts.study)},
        "population": {"file": opts.population.name, "sha256": file_sha256(opts.population),
                       "person": dataclasses.asdict(person)},
        "seed": [opts.seed, index], "wheels": opts.wheels, "deadband": opts.deadband or "study",
        "sets": "analysis" if opts.analysis_sets_only else "all",
    }
    (folder / adata.MANIFEST_JSON).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return folder


class _Recorder:
    """Steps the co-simulation on its clock and keeps every POSE_EVERY-th CMO pose for the MCAP."""

    def __init__(self, mcap: PoseMcapWriter, t_ns: int) -> None:
        self.mcap = mcap
        self.t_ns = t_ns
        self._n = 0
        self._t: list[int] = []
        self._x: list[float] = []
        self._y: list[float] = []
        self._yaw: list[float] = []

    def step(self, sim: CoSimulation, goal: Pose | None) -> tuple[float, float, float]:
        st, _, _, _ = sim.step(goal, DT)
        self.t_ns += round(DT * NS)
        c = st.cmo_pose
        x, y, yaw = float(c.position[0]), float(c.position[1]), c.yaw
        self._n += 1
        if self._n % POSE_EVERY == 0:
            self._t.append(self.t_ns)
            self._x.append(x)
            self._y.append(y)
            self._yaw.append(yaw)
            if len(self._t) >= 2000:
                self.flush()
        return x, y, yaw

    def flush(self) -> None:
        self.mcap.poses(self._t, self._x, self._y, self._yaw)
        self._t, self._x, self._y, self._yaw = [], [], [], []


def report_text(opts: SimOptions, study: Study, population: Population, results: Sequence[TrialResult]) -> str:
    """Markdown: our completion times and scaled path lengths per row of the paper's table, beside its HSR values."""
    lines = [f"# Simulated study: {opts.participants} participant(s), {opts.study.name}, seed {opts.seed}",
             "",
             f"Wheels: {opts.wheels}; deadband: {opts.deadband or 'the study file'}; population: "
             f"{opts.population.name} ({population.provenance.get('fitted', 'not fitted')}).",
             "Sets: those the study marks for the analysis (the paper's setting B). Paper: HSR, setting B.", ""]
    for metric, title in (("completion_time_s", "Completion time (s)"), ("scaled_path_length", "Scaled path length")):
        rows = compare_with_paper(results, metric)
        lines += [f"## {title}", "", "| task | simulated (mean ± SD, n) | paper HSR | mean ratio | SD ratio |",
                  "|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r.row} | {r.mean:.2f} ± {r.sd:.2f} ({r.n}) | {r.paper_mean:.2f} ± {r.paper_sd:.2f} | "
                         f"{r.mean_ratio:.3f} | {r.sd_ratio:.3f} |")
        lines.append("")
    ct = {r.row: r.mean for r in compare_with_paper(results, "completion_time_s")}
    order = ct["t_x±"] < ct["t_y±"] < ct["t_xy±±"]
    lines.append(f"Order of the task groups, x < y < diagonal as in the paper: {'yes' if order else 'NO'} "
                 f"({ct['t_x±']:.2f} / {ct['t_y±']:.2f} / {ct['t_xy±±']:.2f} s).")
    aborted = sum(r.status == "aborted" for r in results)
    if aborted:
        lines.append(f"{aborted} task(s) not completed within {TIMEOUT_S:g} s (recorded as aborted).")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="comanip simulate", description=__doc__.split("\n\n")[0])
    configure(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
