"""The study file: one YAML document that says everything a session needs, loaded once into
frozen dataclasses.

A study file holds the task vocabulary and workspace (the task-set spec, parsed by
`task_sets.spec.load_spec_from_mapping`), how many sets a participant does, the conditions
(named gateway parameters, the `Condition` of `protocols/schemas/common.json`), the condition
of each set and how that order is varied across participants, which sets count for the
analysis, the completion rule, the timing (pause between tasks, familiarization limit), the
questionnaires (pre, post, NASA-TLX after each set) and the study seed.

Errors name the file, the line and the field (``studies/x.yaml:42: conditions[1].k_p: must
be > 0``). Line numbers come from the YAML node tree: the document is composed first, every
field path is mapped to the line of its node, and only then constructed, so a problem found
while validating values still points at its line.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import yaml

from task_sets.spec import SpecError, TaskSpec, load_spec_from_mapping
from task_sets.valid_sets import count_valid_sets

__all__ = [
    "ORDER_SCHEMES",
    "REFERENCE_POINTS",
    "DEADBAND_SHAPES",
    "SCALES",
    "TLX_WEIGHTING",
    "ChangeStep",
    "CompletionRule",
    "ConditionDef",
    "Questionnaire",
    "Study",
    "StudyError",
    "SurveyItem",
    "load_study",
    "load_study_text",
]

OrderScheme = Literal["counterbalanced", "seeded_random", "fixed"]
ORDER_SCHEMES: tuple[str, ...] = ("counterbalanced", "seeded_random", "fixed")
REFERENCE_POINTS: tuple[str, ...] = ("cmo_centre", "end_effector")
DEADBAND_SHAPES: tuple[str, ...] = ("rectangular", "circular")
# scale name -> (lowest point, highest point)
SCALES: dict[str, tuple[int, int]] = {"semantic_differential_7": (1, 7), "likert_5": (1, 5)}
TLX_WEIGHTING: tuple[str, ...] = ("off", "first_set", "every_set")
QUESTIONNAIRE_IDS: tuple[str, ...] = ("pre", "post")

_IDENT_OK = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.:-")


class StudyError(ValueError):
    """A study file that cannot be used: the file, the line (0 if unknown) and the field at fault."""

    def __init__(self, source: str, line: int, field_: str, message: str) -> None:
        self.source = source
        self.line = line
        self.field = field_
        self.message = message
        where = f"{source}:{line}" if line else source
        super().__init__(f"{where}: {field_}: {message}" if field_ else f"{where}: {message}")


@dataclass(frozen=True)
class ConditionDef:
    """One condition: the gateway parameters of a set (k_p, delta_db, v_max of Eqs. 2-4)."""

    name: str
    stiffness_preset: str
    reference_point: str
    k_p: float
    deadband_shape: str
    deadband_m: float
    v_max_mps: float

    def to_payload(self) -> dict[str, Any]:
        """The `Condition` object of the gateway protocol."""
        return {"name": self.name, "stiffness_preset": self.stiffness_preset,
                "reference_point": self.reference_point, "k_p": self.k_p,
                "deadband_shape": self.deadband_shape, "deadband_m": self.deadband_m,
                "v_max_mps": self.v_max_mps}


@dataclass(frozen=True)
class SurveyItem:
    """One questionnaire item on a 7-point semantic differential or a 5-point Likert scale."""

    id: str
    text: str
    scale: str
    anchor_low: str
    anchor_high: str

    @property
    def range(self) -> tuple[int, int]:
        return SCALES[self.scale]

    def to_payload(self) -> dict[str, Any]:
        return {"id": self.id, "text": self.text, "scale": self.scale,
                "anchor_low": self.anchor_low, "anchor_high": self.anchor_high}


@dataclass(frozen=True)
class Questionnaire:
    """The pre- or post-study survey."""

    id: str
    title: str
    items: tuple[SurveyItem, ...]

    def item(self, item_id: str) -> SurveyItem | None:
        return next((i for i in self.items if i.id == item_id), None)


CHANGE_COMMANDS: tuple[str, ...] = ("set_condition", "mrac_settle", "mrac_freeze", "zero")


@dataclass(frozen=True)
class ChangeStep:
    """One step of applying a condition: a gateway command (waiting for its ack) or a wait."""

    command: str | None = None
    wait_s: float = 0.0


DEFAULT_CONDITION_CHANGE = (ChangeStep("set_condition"), ChangeStep("zero"))


@dataclass(frozen=True)
class CompletionRule:
    """A task is complete when the CMO stays within both tolerances of the goal for dwell_s."""

    position_tolerance_m: float
    yaw_tolerance_deg: float
    dwell_s: float


@dataclass(frozen=True)
class Study:
    """A validated study. Durations are in seconds of the study as written; `time_scale`
    multiplies the waits of the procedure (pause, familiarization limit, dwell), so tests and
    the demo can run a whole session fast without a different study file."""

    name: str
    version: int
    seed: int
    consent_form_version: str
    task_spec: TaskSpec
    sets_per_participant: int
    unique_sets_across_participants: bool
    conditions: tuple[ConditionDef, ...]
    order_scheme: str
    set_conditions: tuple[str, ...]
    analysis_conditions: frozenset[str]
    familiarization_condition: str
    familiarization_limit_s: float
    pause_between_tasks_s: float
    condition_retry_s: float
    completion: CompletionRule
    origin_x: float
    origin_y: float
    origin_yaw_deg: float
    goal_z_m: float
    pre: Questionnaire
    post: Questionnaire
    tlx_weighting: str
    condition_change: tuple[ChangeStep, ...] = DEFAULT_CONDITION_CHANGE
    free_text: str = "redact"
    """`privacy.free_text`: what exports and recordings get of free text typed by the operator (notes,
    abort and pause reasons): `keep` it, or `redact` it (experiment_server/privacy.py)."""
    free_text_reason: str = ""
    """`privacy.reason`: why the study chose `free_text` (required with it, shown to the operator)."""
    host_name: str = "label"
    """`privacy.host_name`: `label` (a digest of the host name in manifest.json) or `record` (the name)."""
    lsl_enabled: bool = False
    """`lsl.enabled`: Lab Streaming Layer outlets (docs/lab-integration.md); `serve --lsl` turns them on too."""
    lsl_network: str = "machine"
    """`lsl.network`: `machine` (this PC only, loopback) or `lab` (liblsl's own configuration)."""
    lsl_rate_hz: float = 50.0
    """`lsl.rate_hz`: the nominal rate of the CMO-pose and robot-state streams."""
    lsl_wait_for_recorder_s: float = 0.0
    """`lsl.wait_for_recorder_s`: before the session's first step, wait this long for LabRecorder
    (a consumer of the marker stream), so it has every marker from the first."""
    source: str = field(default="<study>", compare=False)
    digest: str = field(default="", compare=False)
    text: str = field(default="", compare=False, repr=False)
    time_scale: float = 1.0

    def condition(self, name: str) -> ConditionDef:
        for c in self.conditions:
            if c.name == name:
                return c
        raise KeyError(name)

    def questionnaire(self, qid: str) -> Questionnaire:
        if qid == "pre":
            return self.pre
        if qid == "post":
            return self.post
        raise KeyError(qid)

    def counts_for_analysis(self, condition_name: str) -> bool:
        return condition_name in self.analysis_conditions

    def scaled(self, time_scale: float) -> Study:
        """The same study with every server wait multiplied by `time_scale` (> 0)."""
        if not (isinstance(time_scale, (int, float)) and math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time scale must be a number > 0, got {time_scale!r}")
        return replace(self, time_scale=float(time_scale))

    # Effective waits (seconds) after the time scale.
    @property
    def pause_s(self) -> float:
        return self.pause_between_tasks_s * self.time_scale

    @property
    def familiarization_s(self) -> float:
        return self.familiarization_limit_s * self.time_scale

    @property
    def dwell_s(self) -> float:
        return self.completion.dwell_s * self.time_scale

    def change_wait_s(self, step: ChangeStep) -> float:
        return step.wait_s * self.time_scale

    @property
    def retry_s(self) -> float:
        """Not scaled: it waits on the gateway (its ack, the base stopping), not on the study's clock."""
        return self.condition_retry_s


# ------------------------------------------------------------------------- YAML with lines


class _Loader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice (PyYAML would silently keep the last)."""


def _construct_mapping(loader: _Loader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _line_map(node: yaml.Node, path: str, out: dict[str, int]) -> None:
    """field path ("a.b[2].c") -> 1-based line of the node (of the key, for mapping fields)."""
    out.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else "?"
            child = f"{path}.{key}" if path else str(key)
            out[child] = key_node.start_mark.line + 1
            _line_map(value_node, child, out)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _line_map(item, f"{path}[{i}]", out)


class _Ctx:
    """Where errors point: the file and the line of each field path."""

    def __init__(self, source: str, lines: dict[str, int]) -> None:
        self.source = source
        self.lines = lines

    def line(self, path: str) -> int:
        p = path
        while p:
            if p in self.lines:
                return self.lines[p]
            cut = max(p.rfind("."), p.rfind("["))
            p = p[:cut] if cut > 0 else ""
        return self.lines.get("", 0)

    def error(self, path: str, message: str) -> StudyError:
        return StudyError(self.source, self.line(path), path, message)


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _mapping(ctx: _Ctx, value: Any, path: str, allowed: set[str], required: set[str]) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ctx.error(path, f"must be a mapping, got {_kind(value)}")
    for key in value:
        if key not in allowed:
            raise ctx.error(_join(path, str(key)), f"unknown field (allowed: {', '.join(sorted(allowed))})")
    for key in sorted(required):
        if key not in value:
            raise ctx.error(path, f"missing required field {key!r}")
    return value


def _kind(value: Any) -> str:
    return "null" if value is None else f"{type(value).__name__} {value!r}"


def _str(ctx: _Ctx, value: Any, path: str, *, ident: bool = False, max_len: int = 512) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ctx.error(path, f"must be a non-empty string, got {_kind(value)}")
    if len(value) > max_len:
        raise ctx.error(path, f"is {len(value)} characters long; at most {max_len}")
    if ident and (len(value) > 64 or not set(value) <= _IDENT_OK):
        raise ctx.error(path, f"{value!r} must be 1-64 characters of letters, digits and _ . : -")
    return value


def _num(ctx: _Ctx, value: Any, path: str, *, gt: float | None = None, ge: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ctx.error(path, f"must be a finite number, got {_kind(value)}")
    if gt is not None and not value > gt:
        raise ctx.error(path, f"must be > {gt:g}, got {value!r}")
    if ge is not None and not value >= ge:
        raise ctx.error(path, f"must be >= {ge:g}, got {value!r}")
    return float(value)


def _int(ctx: _Ctx, value: Any, path: str, *, ge: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.error(path, f"must be an integer, got {_kind(value)}")
    if ge is not None and value < ge:
        raise ctx.error(path, f"must be >= {ge}, got {value}")
    return value


def _bool(ctx: _Ctx, value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ctx.error(path, f"must be true or false, got {_kind(value)}")
    return value


def _choice(ctx: _Ctx, value: Any, path: str, allowed: Sequence[str]) -> str:
    if value not in allowed:
        raise ctx.error(path, f"must be one of {', '.join(allowed)}; got {_kind(value)}")
    return value


def _list(ctx: _Ctx, value: Any, path: str, *, min_len: int = 1) -> list[Any]:
    if not isinstance(value, list):
        raise ctx.error(path, f"must be a list, got {_kind(value)}")
    if len(value) < min_len:
        raise ctx.error(path, f"must have at least {min_len} entr{'y' if min_len == 1 else 'ies'}")
    return value


# ------------------------------------------------------------------------------ sections


def _condition(ctx: _Ctx, raw: Any, path: str) -> ConditionDef:
    keys = {"name", "stiffness_preset", "reference_point", "k_p", "deadband_shape", "deadband_m", "v_max_mps"}
    m = _mapping(ctx, raw, path, keys, keys)
    return ConditionDef(
        name=_str(ctx, m["name"], _join(path, "name"), ident=True),
        stiffness_preset=_str(ctx, m["stiffness_preset"], _join(path, "stiffness_preset"), max_len=64),
        reference_point=_choice(ctx, m["reference_point"], _join(path, "reference_point"), REFERENCE_POINTS),
        k_p=_num(ctx, m["k_p"], _join(path, "k_p"), gt=0),
        deadband_shape=_choice(ctx, m["deadband_shape"], _join(path, "deadband_shape"), DEADBAND_SHAPES),
        deadband_m=_num(ctx, m["deadband_m"], _join(path, "deadband_m"), ge=0),
        v_max_mps=_num(ctx, m["v_max_mps"], _join(path, "v_max_mps"), gt=0),
    )


def _questionnaire(ctx: _Ctx, raw: Any, path: str, qid: str) -> Questionnaire:
    m = _mapping(ctx, raw, path, {"title", "items"}, {"items"})
    title = _str(ctx, m["title"], _join(path, "title")) if "title" in m else qid
    items: list[SurveyItem] = []
    seen: dict[str, int] = {}
    for i, entry in enumerate(_list(ctx, m["items"], _join(path, "items"))):
        ip = _join(_join(path, "items"), i)
        e = _mapping(ctx, entry, ip, {"id", "text", "scale", "anchor_low", "anchor_high"},
                     {"id", "text", "scale", "anchor_low", "anchor_high"})
        item_id = _str(ctx, e["id"], _join(ip, "id"), ident=True)
        if item_id in seen:
            raise ctx.error(_join(ip, "id"), f"duplicate item id {item_id!r} (also items[{seen[item_id]}])")
        seen[item_id] = i
        items.append(SurveyItem(
            id=item_id,
            text=_str(ctx, e["text"], _join(ip, "text")),
            scale=_choice(ctx, e["scale"], _join(ip, "scale"), tuple(SCALES)),
            anchor_low=_str(ctx, e["anchor_low"], _join(ip, "anchor_low"), max_len=64),
            anchor_high=_str(ctx, e["anchor_high"], _join(ip, "anchor_high"), max_len=64),
        ))
    if len(items) > 200:
        raise ctx.error(_join(path, "items"), f"{len(items)} items; a survey prompt holds at most 200")
    return Questionnaire(qid, title, tuple(items))


_TOP = {"study", "consent", "task_sets", "sets_per_participant", "unique_sets_across_participants", "conditions",
        "condition_order", "condition_change", "analysis", "familiarization", "timing", "completion",
        "workspace_origin", "questionnaires", "privacy", "lsl"}
_TOP_REQUIRED = _TOP - {"unique_sets_across_participants", "workspace_origin", "condition_change", "privacy", "lsl"}
LSL_NETWORKS: tuple[str, ...] = ("machine", "lab")
FREE_TEXT_CHOICES: tuple[str, ...] = ("keep", "redact")
HOST_NAME_CHOICES: tuple[str, ...] = ("label", "record")


def _condition_change(ctx: _Ctx, raw: Any) -> tuple[ChangeStep, ...]:
    steps = []
    for i, entry in enumerate(_list(ctx, raw, "condition_change")):
        path = f"condition_change[{i}]"
        if isinstance(entry, Mapping):
            m = _mapping(ctx, entry, path, {"wait_s"}, {"wait_s"})
            steps.append(ChangeStep(None, _num(ctx, m["wait_s"], _join(path, "wait_s"), ge=0)))
        else:
            steps.append(ChangeStep(_choice(ctx, entry, path, CHANGE_COMMANDS)))
    commands = [st.command for st in steps if st.command]
    if commands[:1] != ["set_condition"]:
        raise ctx.error("condition_change", "must start with set_condition (the other steps need the condition)")
    if commands.count("set_condition") != 1:
        raise ctx.error("condition_change", "must send set_condition exactly once")
    if steps[-1].command is None:
        raise ctx.error(f"condition_change[{len(steps) - 1}]", "a wait at the end does nothing; end with a command")
    return tuple(steps)


def _build(tree: Any, ctx: _Ctx) -> dict[str, Any]:
    top = _mapping(ctx, tree, "", _TOP, _TOP_REQUIRED)

    s = _mapping(ctx, top["study"], "study", {"name", "version", "seed"}, {"name", "version", "seed"})
    out: dict[str, Any] = {
        "name": _str(ctx, s["name"], "study.name", ident=True),
        "version": _int(ctx, s["version"], "study.version", ge=1),
        "seed": _int(ctx, s["seed"], "study.seed", ge=0),
    }
    c = _mapping(ctx, top["consent"], "consent", {"form_version"}, {"form_version"})
    out["consent_form_version"] = _str(ctx, c["form_version"], "consent.form_version", max_len=128)

    try:
        out["task_spec"] = load_spec_from_mapping(top["task_sets"], source=ctx.source, path_prefix="task_sets.")
    except SpecError as exc:
        raise StudyError(ctx.source, ctx.line(exc.field), exc.field, exc.message) from None

    n_sets = _int(ctx, top["sets_per_participant"], "sets_per_participant", ge=1)
    n_valid = count_valid_sets(out["task_spec"])
    if n_sets > n_valid:
        raise ctx.error("sets_per_participant",
                        f"{n_sets} different sets are needed but the task_sets spec has only {n_valid} valid set(s)")
    out["sets_per_participant"] = n_sets
    out["unique_sets_across_participants"] = _bool(
        ctx, top.get("unique_sets_across_participants", False), "unique_sets_across_participants")

    conditions: list[ConditionDef] = []
    names: dict[str, int] = {}
    for i, raw in enumerate(_list(ctx, top["conditions"], "conditions")):
        cond = _condition(ctx, raw, f"conditions[{i}]")
        if cond.name in names:
            raise ctx.error(f"conditions[{i}].name", f"duplicate condition {cond.name!r} (also conditions[{names[cond.name]}])")
        names[cond.name] = i
        conditions.append(cond)
    out["conditions"] = tuple(conditions)

    o = _mapping(ctx, top["condition_order"], "condition_order", {"scheme", "sets"}, {"scheme", "sets"})
    out["order_scheme"] = _choice(ctx, o["scheme"], "condition_order.scheme", ORDER_SCHEMES)
    sets = _list(ctx, o["sets"], "condition_order.sets")
    for i, name in enumerate(sets):
        if name not in names:
            raise ctx.error(f"condition_order.sets[{i}]", f"unknown condition {name!r} (defined: {', '.join(names)})")
    if len(sets) != n_sets:
        raise ctx.error("condition_order.sets",
                        f"lists {len(sets)} set(s) but sets_per_participant is {n_sets}; give one condition per set")
    out["set_conditions"] = tuple(sets)

    if "condition_change" in top:
        out["condition_change"] = _condition_change(ctx, top["condition_change"])

    a = _mapping(ctx, top["analysis"], "analysis", {"conditions"}, {"conditions"})
    counted = _list(ctx, a["conditions"], "analysis.conditions", min_len=0)
    for i, name in enumerate(counted):
        if name not in names:
            raise ctx.error(f"analysis.conditions[{i}]", f"unknown condition {name!r} (defined: {', '.join(names)})")
    out["analysis_conditions"] = frozenset(counted)

    f = _mapping(ctx, top["familiarization"], "familiarization", {"limit_s", "condition"}, {"limit_s", "condition"})
    out["familiarization_limit_s"] = _num(ctx, f["limit_s"], "familiarization.limit_s", gt=0)
    if f["condition"] not in names:
        raise ctx.error("familiarization.condition", f"unknown condition {f['condition']!r} (defined: {', '.join(names)})")
    out["familiarization_condition"] = f["condition"]

    t = _mapping(ctx, top["timing"], "timing", {"pause_between_tasks_s", "condition_retry_s"}, {"pause_between_tasks_s"})
    out["pause_between_tasks_s"] = _num(ctx, t["pause_between_tasks_s"], "timing.pause_between_tasks_s", ge=0)
    out["condition_retry_s"] = _num(ctx, t.get("condition_retry_s", 1.0), "timing.condition_retry_s", gt=0)

    keys = {"position_tolerance_m", "yaw_tolerance_deg", "dwell_s"}
    cr = _mapping(ctx, top["completion"], "completion", keys, keys)
    out["completion"] = CompletionRule(
        position_tolerance_m=_num(ctx, cr["position_tolerance_m"], "completion.position_tolerance_m", gt=0),
        yaw_tolerance_deg=_num(ctx, cr["yaw_tolerance_deg"], "completion.yaw_tolerance_deg", gt=0),
        dwell_s=_num(ctx, cr["dwell_s"], "completion.dwell_s", ge=0),
    )

    w = _mapping(ctx, top.get("workspace_origin", {}), "workspace_origin", {"x", "y", "yaw_deg", "goal_z"}, set())
    out["origin_x"] = _num(ctx, w.get("x", 0.0), "workspace_origin.x")
    out["origin_y"] = _num(ctx, w.get("y", 0.0), "workspace_origin.y")
    out["origin_yaw_deg"] = _num(ctx, w.get("yaw_deg", 0.0), "workspace_origin.yaw_deg")
    out["goal_z_m"] = _num(ctx, w.get("goal_z", 0.0), "workspace_origin.goal_z")

    q = _mapping(ctx, top["questionnaires"], "questionnaires", {"pre", "post", "tlx"}, {"pre", "post", "tlx"})
    out["pre"] = _questionnaire(ctx, q["pre"], "questionnaires.pre", "pre")
    out["post"] = _questionnaire(ctx, q["post"], "questionnaires.post", "post")
    tlx = _mapping(ctx, q["tlx"], "questionnaires.tlx", {"after_each_set", "weighting"}, {"weighting"})
    if not _bool(ctx, tlx.get("after_each_set", True), "questionnaires.tlx.after_each_set"):
        raise ctx.error("questionnaires.tlx.after_each_set", "must be true: the procedure asks the TLX after every set")
    out["tlx_weighting"] = _choice(ctx, tlx["weighting"], "questionnaires.tlx.weighting", TLX_WEIGHTING)

    if "privacy" in top:  # without it: free text redacted, the machine a label (the safe defaults)
        pv = _mapping(ctx, top["privacy"], "privacy", {"free_text", "reason", "host_name"}, {"free_text", "reason"})
        out["free_text"] = _choice(ctx, pv["free_text"], "privacy.free_text", FREE_TEXT_CHOICES)
        out["free_text_reason"] = _str(ctx, pv["reason"], "privacy.reason", max_len=500)
        out["host_name"] = _choice(ctx, pv.get("host_name", "label"), "privacy.host_name", HOST_NAME_CHOICES)
    if "lsl" in top:  # without it: no LSL outlets unless `serve --lsl`
        ls = _mapping(ctx, top["lsl"], "lsl", {"enabled", "network", "rate_hz", "wait_for_recorder_s"}, set())
        out["lsl_wait_for_recorder_s"] = _num(ctx, ls.get("wait_for_recorder_s", 0.0), "lsl.wait_for_recorder_s", ge=0)
        out["lsl_enabled"] = _bool(ctx, ls.get("enabled", True), "lsl.enabled")
        out["lsl_network"] = _choice(ctx, ls.get("network", "machine"), "lsl.network", LSL_NETWORKS)
        out["lsl_rate_hz"] = _num(ctx, ls.get("rate_hz", 50.0), "lsl.rate_hz", gt=0)
        if out["lsl_rate_hz"] > 1000:
            raise ctx.error("lsl.rate_hz", f"at most 1000 (the gateway's own rate is lower), got {out['lsl_rate_hz']:g}")
    return out


def load_study_text(text: str, source: str = "<study>") -> Study:
    """Parse and validate a study file's text; raises StudyError naming source, line and field."""
    try:
        node = yaml.compose(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise _yaml_error(source, exc) from None
    if node is None:
        raise StudyError(source, 0, "", "the file is empty; expected a study mapping")
    lines: dict[str, int] = {}
    _line_map(node, "", lines)
    ctx = _Ctx(source, lines)
    loader = _Loader("")
    try:
        tree = loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise _yaml_error(source, exc) from None
    finally:
        loader.dispose()
    fields_ = _build(tree, ctx)
    digest = hashlib.sha256(text.encode("utf-8")).hexdigest()
    return Study(**fields_, source=source, digest=digest, text=text)


def _yaml_error(source: str, exc: yaml.YAMLError) -> StudyError:
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    return StudyError(source, mark.line + 1 if mark else 0, "", f"not valid YAML: {problem}")


def load_study(path: str | Path) -> Study:
    """Read and validate a study file."""
    source = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise StudyError(source, 0, "", f"cannot read the study file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise StudyError(source, 0, "", "not a YAML file (not UTF-8 text)") from None
    return load_study_text(text, source)
