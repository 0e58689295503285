"""`comanip tasksets ...`: count, list, show, sample and plan the valid task sets.

Every action takes ``--spec FILE`` (default: the paper's spec, task_sets/paper.yaml).
A bad spec, rank, seed or id prints one line naming what is wrong and exits 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Iterable

from task_sets.counterbalance import ORDER_METHODS, balanced_latin_square, participants_for_full_balance
from task_sets.generate import csv_lines, json_lines
from task_sets.plan import ParticipantPlan, PlanError, plan_for_participant
from task_sets.sampling import sample_rank
from task_sets.spec import SpecError, TaskSpec, default_spec, format_exact, load_spec
from task_sets.valid_sets import count_valid_sets, rank, unrank, waypoints

PROG = "comanip tasksets"


def configure(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    def action(name: str, help_: str) -> argparse.ArgumentParser:
        sub = actions.add_parser(name, help=help_, description=help_)
        sub.add_argument("--spec", metavar="FILE",
                         help="YAML task-set spec (default: the paper's, task_sets/paper.yaml)")
        return sub

    action("count", "print the number of valid sets")
    sub = action("list", "write every valid set with its rank, in rank order")
    sub.add_argument("--format", choices=("csv", "json"), default="csv")
    sub = action("show", "show the valid set at RANK and the poses it passes through")
    sub.add_argument("rank", type=int, metavar="RANK")
    sub.add_argument("--format", choices=("text", "json"), default="text")
    sub = action("sample", "draw one valid set uniformly at random from a seed")
    sub.add_argument("--seed", type=int, required=True, metavar="N")
    sub.add_argument("--format", choices=("text", "json"), default="text")
    sub = action("plan", "print a participant's plan of distinct valid sets")
    sub.add_argument("--participant", required=True, metavar="ID", help="pseudonymous participant id")
    sub.add_argument("--seed", type=int, required=True, metavar="N", help="study seed")
    sub.add_argument("--sets", type=int, default=16, metavar="K", help="number of sets (default 16)")
    sub.add_argument("--conditions", metavar="A,B,...", help="one condition label per set, comma-separated")
    sub.add_argument("--order", choices=ORDER_METHODS, default="latin", help="condition order (default latin)")
    sub.add_argument("--index", type=int, metavar="K", help="participant's 0-based enrolment index (for latin)")
    sub.add_argument("--format", choices=("text", "json"), default="text")
    action("demo", "a short demonstration: count, a sample, a plan, a Latin square")


def _spec(args: argparse.Namespace) -> TaskSpec:
    return load_spec(args.spec) if args.spec else default_spec()


def _write(lines: Iterable[str]) -> None:
    out = sys.stdout
    for line in lines:
        out.write(line)


def _set_lines(spec: TaskSpec, r: int) -> list[str]:
    tasks = unrank(spec, r)
    poses = waypoints(spec, tasks)
    width = max(len(n) for n in spec.task_names)
    head = f"  {'#':>2}  {'task':<{width}}  pose after (x, y) m" + (", yaw deg" if spec.has_yaw else "")
    lines = [f"rank {r} of {count_valid_sets(spec)}" + (f" ({spec.name})" if spec.name else ""), head]
    for k, (name, pose) in enumerate(zip(tasks, poses[1:]), start=1):
        where = f"({format_exact(pose.x)}, {format_exact(pose.y)})"
        if spec.has_yaw:
            where += f", {format_exact(pose.yaw)}"
        lines.append(f"  {k:>2}  {name:<{width}}  {where}")
    return lines


def _set_json(spec: TaskSpec, r: int) -> str:
    tasks = unrank(spec, r)
    poses = [{"x": float(p.x), "y": float(p.y), "yaw_deg": float(p.yaw)} for p in waypoints(spec, tasks)]
    return json.dumps({"rank": r, "n_valid": count_valid_sets(spec), "tasks": list(tasks), "poses": poses})


def _plan_lines(plan: ParticipantPlan, spec: TaskSpec) -> list[str]:
    lines = [
        f"participant {plan.participant_id}, study seed {plan.study_seed}: {len(plan.sets)} of "
        f"{plan.n_valid} valid sets" + (f" ({spec.name})" if spec.name else ""),
        f"child seed {plan.seed} (spec digest {plan.spec_digest[:12]})",
    ]
    if plan.condition_order:
        lines.append(f"conditions ordered by {plan.condition_order}"
                     + (f", participant index {plan.participant_index}" if plan.participant_index is not None else ""))
    width = max((len(s.condition or "") for s in plan.sets), default=0)
    rank_width = len(str(plan.n_valid - 1))
    for s in plan.sets:
        cond = f"  {s.condition:<{width}}" if s.condition is not None else ""
        lines.append(f"  set {s.index:>2}  rank {s.rank:>{rank_width}}{cond}  {' '.join(s.tasks)}")
    return lines


def _demo() -> list[str]:
    paper = default_spec()
    n = len(paper.tasks)
    listed = sum(1 for _ in csv_lines(paper)) - 1
    lines = [
        "comanip task sets: the paper's vocabulary and 2 m x 2 m workspace (task_sets/paper.yaml)",
        f"  tasks: {' '.join(paper.task_names)}",
        f"  {math.factorial(n)} orderings, {count_valid_sets(paper)} stay inside the region "
        f"(counted by dynamic programming; listing them gives {listed})",
        "",
        "A uniform random valid set (seed 7), with the pose after each task:",
    ]
    r = sample_rank(paper, 7)
    lines += ["  " + line for line in _set_lines(paper, r)]
    lines.append(f"  rank(unrank({r})) = {rank(paper, unrank(paper, r))}")
    rotations = load_spec(os.path.join(os.path.dirname(__file__), "paper_plus_rotations.yaml"))
    lines += [
        "",
        f"12-task vocabulary (plus rotations t_yaw+-90, t_yaw+-180, |yaw| <= 180 deg): "
        f"{math.factorial(len(rotations.tasks))} orderings, {count_valid_sets(rotations)} valid",
        "",
        "First 4 sets of participant P01's plan (study seed 2024), conditions by balanced Latin square:",
    ]
    plan = plan_for_participant(paper, 2024, "P01", n_sets=4, conditions=["A", "B", "C", "D"],
                                order="latin", participant_index=0)
    lines += ["  " + line for line in _plan_lines(plan, paper)]
    lines += ["", "Balanced Latin square for 4 conditions (one row per participant, repeat every "
              f"{participants_for_full_balance(4)}; 5 conditions need {participants_for_full_balance(5)}):"]
    lines += ["  " + " ".join("ABCD"[i] for i in row) for row in balanced_latin_square(4)]
    return lines


def _run(args: argparse.Namespace) -> int:
    if args.action == "demo":
        print("\n".join(_demo()))
        return 0
    spec = _spec(args)
    if args.action == "count":
        print(count_valid_sets(spec))
    elif args.action == "list":
        _write(csv_lines(spec) if args.format == "csv" else json_lines(spec))
    elif args.action in ("show", "sample"):
        r = args.rank if args.action == "show" else sample_rank(spec, args.seed)
        if args.format == "json":
            print(_set_json(spec, r))
        else:
            print("\n".join(_set_lines(spec, r)))
    elif args.action == "plan":
        conditions = None if args.conditions is None else [c.strip() for c in args.conditions.split(",")]
        plan = plan_for_participant(spec, args.seed, args.participant, n_sets=args.sets,
                                    conditions=conditions, order=args.order, participant_index=args.index)
        if args.format == "json":
            print(json.dumps(plan.to_dict(), indent=2))
        else:
            print("\n".join(_plan_lines(plan, spec)))
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (SpecError, PlanError, ValueError, TypeError) as exc:
        print(f"{PROG} {args.action}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # `comanip tasksets list | head`: the reader left; stop quietly.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
