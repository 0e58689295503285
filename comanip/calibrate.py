"""Fit the simulated participants to the paper's HSR table: `python -m comanip.calibrate`.

The procedure (docs/simulation.md), reproducible from its seed:

1. Simulate the paper's design with the current population: `--participants` people (19, the
   paper's) through studies/paper.yaml's analysed sets on the co-simulation, the paper's wheel
   strategy, the same seeds every round (common random numbers, so a change of the parameters,
   not of the draws, moves the results).
2. Compare per row of the paper's completion-time table and the overall scaled path length, and
   move each free parameter by the ratio of the statistic it mainly sets (damped, in log space):
   the x-tasks' mean -> both duration terms and (inversely) the push limit `force_max_n` (a
   person pushing at their limit is as slow as the robot lets them be); diagonal over straight ->
   `duration_per_m_s`; y over x -> the arm's sideways and twist stiffness `k_y_scale`; x- over x+ -> the bellows' bias; the SD ->
   the between- and within-person spreads; the scaled path length -> the path wobble. The
   sensitivity of each pair is measured from the previous round (a secant), starting at 1.
3. Stop when every target is within its tolerance (mean 5 %, SD 10 %, path 5 %) or after
   `--rounds`; write gateway/sim/population.yaml with the values of the round nearest the targets
   (the worst residual in units of its tolerance), the targets, that round's residuals, every
   round's statistics and how it was run.

`split_diagonal` (how often a person makes a diagonal x first, then y) stays at the value in the
file: the paper says only that some did.

`--pilot SESSIONS...` fits to a lab's own recorded sessions instead of the paper's table: the
same statistics, computed by the analysis from their trials (the sets they mark for the analysis).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from analysis.data import find_sessions, load_session
from analysis.paper import PAPER_HSR, compare_with_paper
from analysis.report import trial_result
from analysis.tables import TrialResult
from comanip.simulate import SimOptions, simulate
from experiment_server.study import load_study
from gateway.sim.population import DEFAULT_POPULATION, FREE_PARAMETERS, Population, load_population, save_population

ROOT = Path(__file__).resolve().parents[1]
PAPER_STUDY = ROOT / "studies" / "paper.yaml"
MEAN_TOL, SD_TOL, PATH_TOL = 0.05, 0.10, 0.05
DAMPING = 0.7
MAX_STEP = 1.35  # at most this factor per round: the statistics are noisy (304 trials a round)


def statistics(results: Sequence[TrialResult]) -> dict[str, float]:
    """The statistics the fit matches, from the analysis' own per-trial metrics."""
    ct = {r.row: r for r in compare_with_paper(results, "completion_time_s")}
    path = {r.row: r for r in compare_with_paper(results, "scaled_path_length")}
    return {
        "x": ct["t_x±"].mean, "x-/x+": ct["t_x-"].mean / ct["t_x+"].mean, "y/x": ct["t_y±"].mean / ct["t_x±"].mean,
        "xy/x": ct["t_xy±±"].mean / ct["t_x±"].mean, "sd": ct["Overall"].sd, "path-1": path["Overall"].mean - 1.0,
    }


def pilot_targets(paths: Sequence[Path]) -> dict[str, float]:
    """The fit's statistics of recorded sessions (a lab's pilot), as the analysis computes them."""
    found, notes = find_sessions(paths)
    for note in notes:
        print(f"calibrate: {note}", file=sys.stderr)
    results = [trial_result(tr, 0.0)[0] for folder in found for tr in load_session(folder).trials]
    if not any(r.status == "completed" and r.counts_for_analysis for r in results):
        raise SystemExit("calibrate: no completed trial in the analysed sets of the pilot sessions")
    return statistics(results)


def targets() -> dict[str, float]:
    t, p = PAPER_HSR["completion_time_s"], PAPER_HSR["scaled_path_length"]
    return {"x": t["t_x±"][0], "x-/x+": t["t_x-"][0] / t["t_x+"][0], "y/x": t["t_y±"][0] / t["t_x±"][0],
            "xy/x": t["t_xy±±"][0] / t["t_x±"][0], "sd": t["Overall"][1], "path-1": p["Overall"][0] - 1.0}


# statistic -> the parameters it moves (all by the same factor)
LEVERS: dict[str, tuple[str, ...]] = {
    "x": ("duration_base_s", "duration_per_m_s", "force_max_inv"), "xy/x": ("duration_per_m_s",), "y/x": ("k_y_scale",),
    "x-/x+": ("bias_factor",), "sd": ("pace_sd", "duration_sd"), "path-1": ("wobble",),
}


# Levers that are a function of a field: a time grows with 1 / the push limit, x- / x+ with 1 + the bias.
_DERIVED: dict[str, tuple[str, Callable[[float], float], Callable[[float], float]]] = {
    "bias_factor": ("bellows_bias", lambda v: 1.0 + v, lambda f: f - 1.0),
    "force_max_inv": ("force_max_n", lambda v: 1.0 / v, lambda f: 1.0 / f),
}


def _get(values: dict[str, float], pop: Population, name: str) -> float:
    field, to_lever, _ = _DERIVED.get(name, (name, float, float))
    return to_lever(values.get(field, getattr(pop, field)))


def _set(values: dict[str, float], name: str, lever: float) -> None:
    field, _, from_lever = _DERIVED.get(name, (name, float, float))
    values[field] = from_lever(lever)


def step(pop: Population, got: dict[str, float], want: dict[str, float],
         gain: dict[str, float]) -> Population:
    """One damped multiplicative update of every lever toward its target."""
    values: dict[str, float] = {}
    for stat, names in LEVERS.items():
        factor = (want[stat] / got[stat]) ** (DAMPING / gain[stat]) if got[stat] > 0 else 1.0
        factor = min(MAX_STEP, max(1.0 / MAX_STEP, factor))
        for name in names:
            _set(values, name, _get(values, pop, name) * factor)
    return dataclasses.replace(pop, **values)


def _tolerances(want: dict[str, float]) -> dict[str, float]:
    return {k: {"sd": SD_TOL, "path-1": PATH_TOL * (1.0 + want["path-1"]) / want["path-1"]}.get(k, MEAN_TOL)
            for k in want}


def score(got: dict[str, float], want: dict[str, float]) -> float:
    """The worst residual in units of its tolerance (<= 1: converged)."""
    tol = _tolerances(want)
    return max(abs(got[k] / want[k] - 1.0) / tol[k] for k in want)


def converged(got: dict[str, float], want: dict[str, float]) -> bool:
    return score(got, want) <= 1.0


def run_round(pop: Population, participants: int, sets: int, seed: int, jobs: int, work: Path) -> list[TrialResult]:
    path = work / "population.yaml"
    save_population(pop, path, "a calibration round")
    out = work / "sessions"
    shutil.rmtree(out, ignore_errors=True)
    opts = SimOptions(study=PAPER_STUDY, participants=participants, out=out, seed=seed, analysis_sets_only=True,
                      max_sets=sets, population=path, jobs=jobs)
    _, results = simulate(opts, load_study(PAPER_STUDY), pop)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m comanip.calibrate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--participants", type=int, default=19, help="simulated people per round (the paper's 19)")
    parser.add_argument("--sets", type=int, default=2,
                        help="analysed sets per person per round (each has all 8 tasks; the paper's 6 to validate)")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--jobs", type=int, default=0)
    parser.add_argument("--start", type=Path, default=DEFAULT_POPULATION, help="the population to start from")
    parser.add_argument("--out", type=Path, default=DEFAULT_POPULATION, help="where the fitted population goes")
    parser.add_argument("--pilot", type=Path, nargs="+", default=None, metavar="SESSIONS",
                        help="fit to these recorded sessions (folders, or folders holding them) instead of the paper")
    args = parser.parse_args(argv)
    pop = load_population(args.start)
    want = pilot_targets(args.pilot) if args.pilot else targets()
    gain = dict.fromkeys(LEVERS, 1.0)
    previous: tuple[Population, dict[str, float]] | None = None
    best: tuple[Population, dict[str, float], int] | None = None
    history: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory(prefix="comanip-calibrate-") as tmp:
        for k in range(1, args.rounds + 1):
            got = statistics(run_round(pop, args.participants, args.sets, args.seed, args.jobs, Path(tmp)))
            history.append({"round": k, **{s: round(v, 4) for s, v in got.items()}, "score": round(score(got, want), 3),
                            "values": {f: round(float(getattr(pop, f)), 4) for f in FREE_PARAMETERS}})
            print(f"round {k}: " + ", ".join(f"{s} {got[s]:.3f} (paper {want[s]:.3f})" for s in want)
                  + f"; worst residual {score(got, want):.2f} tolerances", flush=True)
            if best is None or score(got, want) < score(best[1], want):
                best = (pop, got, k)
            if converged(got, want):
                break
            if previous is not None:  # the measured sensitivity d log(stat) / d log(lever), kept in [0.2, 5]
                before_pop, before = previous
                for stat, names in LEVERS.items():
                    d_lever = math.log(_get({}, pop, names[0]) / _get({}, before_pop, names[0]))
                    if abs(d_lever) > 1e-3 and got[stat] > 0 and before[stat] > 0:
                        gain[stat] = min(3.0, max(0.3, math.log(got[stat] / before[stat]) / d_lever))
            previous = (pop, got)
            pop = step(pop, got, want, gain)
    assert best is not None
    pop, got, k_best = best  # the round nearest the targets (the last one moved on from it)
    residuals = {s: round(got[s] / want[s] - 1.0, 4) for s in want}
    pop = dataclasses.replace(pop, provenance={
        "fitted": f"fitted {datetime.date.today().isoformat()} by python -m comanip.calibrate "
                  f"--participants {args.participants} --sets {args.sets} --seed {args.seed} "
                  f"(round {k_best} of {len(history)}, the nearest the targets)",
        "targets": (f"pilot sessions {[str(p) for p in args.pilot]}" if args.pilot else
                    "the seed paper's HSR (setting B) completion-time table and overall scaled path length"),
        "target_values": {s: round(v, 4) for s, v in want.items()},
        "residuals": residuals, "converged": converged(got, want), "history": history,
    })
    save_population(pop, args.out, "Simulated participants (gateway/sim/population.py), fitted to the paper's HSR "
                                   "table by `python -m comanip.calibrate`;\nsee docs/simulation.md. Edit by re-running "
                                   "the fit, not by hand.")
    print(f"wrote {args.out} (residuals {residuals})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
