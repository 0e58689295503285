"""The task vocabulary and workspace, read from data (a YAML spec).

A spec says which tasks make up a set, how far each moves the co-manipulated
object (CMO), the region the object must stay inside, and whether the set must
end where it started. Frame: right-handed, z up, +x forward, +y left, metres;
yaw in degrees, counter-clockwise positive, accumulated without wrapping.

Every number is held as an exact ``Fraction`` (a YAML float is taken as the
decimal it was written as, e.g. ``0.1`` is exactly 1/10), so floating-point
error can never move a position across the region's edge and change a count.

Errors are ``SpecError``s carrying the source and the field, so the experiment
server can reuse this parser on a sub-tree of a study file
(``load_spec_from_mapping(tree, source=path, path_prefix="task_sets.")``).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "MAX_TASKS",
    "PAPER_TASKS",
    "SpecError",
    "Task",
    "TaskSpec",
    "Workspace",
    "default_spec",
    "format_exact",
    "load_spec",
    "load_spec_from_mapping",
    "spec_digest",
]

# The exact count keeps one table entry per subset of tasks (2^n of them).
MAX_TASKS = 20

_NAME_RE = re.compile(r"^[^\s,]+$")


class SpecError(ValueError):
    """A spec that cannot be used, with the file and the field at fault."""

    def __init__(self, source: str, field_: str, message: str) -> None:
        self.source = source
        self.field = field_
        self.message = message
        where = f"{source}: {field_}" if field_ else source
        super().__init__(f"{where}: {message}")

    def relocated(self, source: str, path_prefix: str = "") -> SpecError:
        """The same error as seen from `source`, its field under `path_prefix`."""
        field_ = f"{path_prefix}{self.field}" if self.field else path_prefix.rstrip(".")
        return SpecError(source, field_, self.message)


def _exact(value: Fraction | int | float) -> Fraction:
    """An exact value; a float becomes the shortest decimal that prints as it."""
    if isinstance(value, float):
        return Fraction(repr(value))
    return Fraction(value)


@dataclass(frozen=True)
class Task:
    """One motion of the CMO: a displacement (dx, dy) in metres and a yaw change in degrees."""

    name: str
    dx: Fraction
    dy: Fraction
    dyaw: Fraction = Fraction(0)

    def __post_init__(self) -> None:
        for attr in ("dx", "dy", "dyaw"):
            object.__setattr__(self, attr, _exact(getattr(self, attr)))


@dataclass(frozen=True)
class Workspace:
    """The closed region the CMO must stay inside, centred on the start pose.

    Positions must satisfy |x| <= half_extent_x and |y| <= half_extent_y; when
    half_extent_yaw is set, |accumulated yaw| <= half_extent_yaw as well.
    """

    half_extent_x: Fraction
    half_extent_y: Fraction
    half_extent_yaw: Fraction | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "half_extent_x", _exact(self.half_extent_x))
        object.__setattr__(self, "half_extent_y", _exact(self.half_extent_y))
        if self.half_extent_yaw is not None:
            object.__setattr__(self, "half_extent_yaw", _exact(self.half_extent_yaw))


@dataclass(frozen=True)
class TaskSpec:
    """A validated vocabulary (in its rank order) plus workspace and end rule."""

    tasks: tuple[Task, ...]
    workspace: Workspace
    end_at_start: bool = False
    name: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        _check(self)
        # Specs key the cached counting tables; hashing Fractions on every lookup would cost
        # more than a draw, so the hash is computed once (the spec is immutable).
        object.__setattr__(self, "_hash", hash((self.tasks, self.workspace, self.end_at_start)))

    def __hash__(self) -> int:
        return self._hash  # type: ignore[attr-defined, no-any-return]

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.tasks)

    @property
    def has_yaw(self) -> bool:
        return any(t.dyaw != 0 for t in self.tasks)


# The paper's eight planar translations, ±1 m; t_xy+- is (+1, -1), i.e. forward and right.
PAPER_TASKS: tuple[Task, ...] = (
    Task("t_x+", Fraction(1), Fraction(0)),
    Task("t_x-", Fraction(-1), Fraction(0)),
    Task("t_y+", Fraction(0), Fraction(1)),
    Task("t_y-", Fraction(0), Fraction(-1)),
    Task("t_xy++", Fraction(1), Fraction(1)),
    Task("t_xy--", Fraction(-1), Fraction(-1)),
    Task("t_xy+-", Fraction(1), Fraction(-1)),
    Task("t_xy-+", Fraction(-1), Fraction(1)),
)
_PAPER_BY_NAME = {t.name: t for t in PAPER_TASKS}


def format_exact(q: Fraction) -> str:
    """An exact value for people: an integer as is, anything else as a short decimal."""
    return str(q.numerator) if q.denominator == 1 else f"{float(q):g}"


def _check(spec: TaskSpec) -> None:
    """Reject a spec that no set could satisfy or that would make counts ambiguous."""
    src = "<TaskSpec>"
    if not spec.tasks:
        raise SpecError(src, "tasks", "the vocabulary is empty; list at least one task")
    if len(spec.tasks) > MAX_TASKS:
        raise SpecError(src, "tasks", f"{len(spec.tasks)} tasks; at most {MAX_TASKS} are supported")
    ws = spec.workspace
    for axis in ("x", "y", "yaw"):
        half = getattr(ws, f"half_extent_{axis}")
        if half is not None and half <= 0:
            raise SpecError(
                src, f"workspace.half_extent_{axis}",
                f"must be > 0 (got {format_exact(half)}); a region of zero size holds no motion")
    seen_names: dict[str, int] = {}
    seen_moves: dict[tuple[Fraction, Fraction, Fraction], int] = {}
    for i, task in enumerate(spec.tasks):
        where = f"tasks[{i}]"
        if not isinstance(task.name, str) or not _NAME_RE.match(task.name):
            raise SpecError(src, f"{where}.name",
                            f"must be a non-empty name without spaces or commas (got {task.name!r})")
        if task.name in seen_names:
            raise SpecError(src, f"{where}.name", f"duplicate task {task.name!r} (also tasks[{seen_names[task.name]}])")
        seen_names[task.name] = i
        move = (task.dx, task.dy, task.dyaw)
        if move == (0, 0, 0):
            raise SpecError(src, where, f"task {task.name!r} does not move (dx = dy = dyaw = 0)")
        if move in seen_moves:
            other = spec.tasks[seen_moves[move]].name
            raise SpecError(src, where, f"duplicate task: {task.name!r} moves exactly as {other!r}")
        seen_moves[move] = i
        for attr, half, unit in (("dx", ws.half_extent_x, "m"), ("dy", ws.half_extent_y, "m"),
                                 ("dyaw", ws.half_extent_yaw, "deg")):
            value = getattr(task, attr)
            if half is not None and abs(value) > 2 * half:
                axis = attr[1:]
                raise SpecError(
                    src, f"{where}.{attr}",
                    f"task {task.name!r} moves {format_exact(value)} {unit}, longer than the region's "
                    f"{format_exact(2 * half)} {unit} (2 x half_extent_{axis}); it can never fit")
    if spec.end_at_start:
        total = tuple(sum((getattr(t, a) for t in spec.tasks), Fraction(0)) for a in ("dx", "dy", "dyaw"))
        if total != (0, 0, 0):
            raise SpecError(
                src, "end_at_start",
                "true, but the tasks add up to (dx, dy, dyaw) = "
                f"({', '.join(format_exact(v) for v in total)}) in every order, so no set ends at the start")


def _number(value: Any, field_: str, src: str) -> Fraction:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SpecError(src, field_, f"must be a number, got {type(value).__name__} {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise SpecError(src, field_, f"must be a finite number, got {value!r}")
    return _exact(value)


def _keys(mapping: Mapping[Any, Any], allowed: set[str], required: set[str], field_: str, src: str) -> None:
    prefix = f"{field_}." if field_ else ""
    for key in mapping:
        if key not in allowed:
            raise SpecError(src, f"{prefix}{key}", f"unknown field (allowed: {', '.join(sorted(allowed))})")
    for key in sorted(required):
        if key not in mapping:
            raise SpecError(src, f"{prefix}{key}", "missing (required)")


def _task(entry: Any, i: int, src: str) -> Task:
    where = f"tasks[{i}]"
    if isinstance(entry, str):
        if entry not in _PAPER_BY_NAME:
            raise SpecError(
                src, where,
                f"unknown task name {entry!r}; a bare name must be one of the paper's tasks "
                f"({', '.join(_PAPER_BY_NAME)}), otherwise give a mapping with name, dx, dy")
        return _PAPER_BY_NAME[entry]
    if not isinstance(entry, Mapping):
        raise SpecError(src, where, f"must be a task name or a mapping with name, dx, dy, got {type(entry).__name__}")
    _keys(entry, {"name", "dx", "dy", "dyaw"}, {"name", "dx", "dy"}, where, src)
    name = entry["name"]
    if not isinstance(name, str):
        raise SpecError(src, f"{where}.name", f"must be a string, got {type(name).__name__} {name!r}")
    return Task(
        name,
        _number(entry["dx"], f"{where}.dx", src),
        _number(entry["dy"], f"{where}.dy", src),
        _number(entry.get("dyaw", 0), f"{where}.dyaw", src),
    )


def load_spec_from_mapping(mapping: Any, source: str = "<mapping>", path_prefix: str = "") -> TaskSpec:
    """Build a spec from parsed YAML/JSON; errors name `source` and `path_prefix` + field.

    Top-level fields: ``tasks`` (list of a paper task name or ``{name, dx, dy, dyaw?}``),
    ``workspace`` (``{half_extent_x, half_extent_y, half_extent_yaw?}``), and optional
    ``end_at_start`` (bool, default false) and ``name`` (string).
    """
    try:
        if mapping is None:
            raise SpecError("<TaskSpec>", "", "is empty; expected a mapping with tasks and workspace")
        if not isinstance(mapping, Mapping):
            raise SpecError("<TaskSpec>", "",
                            f"must be a mapping with tasks and workspace, got {type(mapping).__name__}")
        _keys(mapping, {"name", "tasks", "workspace", "end_at_start"}, {"tasks", "workspace"}, "", "<TaskSpec>")
        raw_tasks = mapping["tasks"]
        if not isinstance(raw_tasks, list):
            raise SpecError("<TaskSpec>", "tasks", f"must be a list of tasks, got {type(raw_tasks).__name__}")
        tasks = tuple(_task(entry, i, "<TaskSpec>") for i, entry in enumerate(raw_tasks))
        raw_ws = mapping["workspace"]
        if not isinstance(raw_ws, Mapping):
            raise SpecError("<TaskSpec>", "workspace", f"must be a mapping, got {type(raw_ws).__name__}")
        _keys(raw_ws, {"half_extent_x", "half_extent_y", "half_extent_yaw"},
              {"half_extent_x", "half_extent_y"}, "workspace", "<TaskSpec>")
        yaw = raw_ws.get("half_extent_yaw")
        workspace = Workspace(
            _number(raw_ws["half_extent_x"], "workspace.half_extent_x", "<TaskSpec>"),
            _number(raw_ws["half_extent_y"], "workspace.half_extent_y", "<TaskSpec>"),
            None if yaw is None else _number(yaw, "workspace.half_extent_yaw", "<TaskSpec>"),
        )
        end_at_start = mapping.get("end_at_start", False)
        if not isinstance(end_at_start, bool):
            raise SpecError("<TaskSpec>", "end_at_start", f"must be true or false, got {end_at_start!r}")
        name = mapping.get("name", "")
        if not isinstance(name, str):
            raise SpecError("<TaskSpec>", "name", f"must be a string, got {type(name).__name__}")
        return TaskSpec(tasks, workspace, end_at_start, name)
    except SpecError as exc:
        raise exc.relocated(source, path_prefix) from None


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice (PyYAML would silently keep the last)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def load_spec(path: str | Path) -> TaskSpec:
    """Read and validate a YAML spec file."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise SpecError(source, "", f"cannot read the spec file: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise SpecError(source, "", "not a YAML file (not UTF-8 text)") from None
    try:
        tree = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise SpecError(source, "", f"not valid YAML{where}: {problem}") from None
    return load_spec_from_mapping(tree, source=source)


def default_spec() -> TaskSpec:
    """The paper's spec, shipped as ``task_sets/paper.yaml``."""
    return load_spec(resources.files("task_sets") / "paper.yaml")  # type: ignore[arg-type]


def spec_digest(spec: TaskSpec) -> str:
    """SHA-256 of what ranks depend on (task order and moves, region, end rule), not the name."""
    ws = spec.workspace
    canonical = {
        "tasks": [[t.name, str(t.dx), str(t.dy), str(t.dyaw)] for t in spec.tasks],
        "workspace": [str(ws.half_extent_x), str(ws.half_extent_y),
                      None if ws.half_extent_yaw is None else str(ws.half_extent_yaw)],
        "end_at_start": spec.end_at_start,
    }
    return hashlib.sha256(json.dumps(canonical, separators=(",", ":")).encode()).hexdigest()
