"""The analysis input: typed records of one recorded session, and the loaders that read them.

A session folder holds (the contract is in docs/analysis.md):

    SESSION/tables/trials.csv          one row per trial attempt
    SESSION/tables/tlx.csv             one row per NASA-TLX administration
    SESSION/tables/survey_answers.csv  one row per answered survey item
    SESSION/plan.json, manifest.json   the saved plan and the provenance manifest
    SESSION/session.mcap               CMO poses on /cmo_pose (JSON envelopes)

Loading never stops at the first bad thing: a missing table, a bad row or a truncated MCAP
becomes one line in `SessionData.problems` saying what was skipped and why, and the rest is
used. Only the dataclasses are the interface; everything else here is reading files.
"""

from __future__ import annotations

import bisect
import csv
import io
import json
import math
import os
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import CRCValidationError, StreamReader

from analysis.metrics import check_trajectory
from experiment_server.tlx import SUBSCALES, TlxError, raw_tlx, validate_ratings, validate_weights, weighted_tlx
from protocols.poses import quaternion_yaw, stamp_ns

TRIALS_CSV = "tables/trials.csv"
TLX_CSV = "tables/tlx.csv"
SURVEY_CSV = "tables/survey_answers.csv"
PLAN_JSON = "plan.json"
MANIFEST_JSON = "manifest.json"
SESSION_MCAP = "session.mcap"
CMO_POSE_TOPIC = "/cmo_pose"
WORLD_FRAME = "world"

TRIAL_COLUMNS = (
    "participant_id", "session_id", "set_index", "condition", "counts_for_analysis", "task", "attempt",
    "status", "go_ns", "completed_ns", "goal_x", "goal_y", "goal_yaw", "start_x", "start_y",
)  # fmt: skip
TLX_COLUMNS = (
    "participant_id", "session_id", "set_index", "condition", *SUBSCALES, "weighted", "weights",
    "raw_score", "weighted_score",
)  # fmt: skip
SURVEY_COLUMNS = (
    "participant_id", "session_id", "questionnaire", "item_id", "scale", "value", "anchor_low", "anchor_high",
)  # fmt: skip

TRIAL_STATUSES = ("completed", "aborted")
QUESTIONNAIRES = ("pre", "post")
SCALES: dict[str, tuple[int, int]] = {"semantic_differential_7": (1, 7), "likert_5": (1, 5)}

# Poses kept around each trial so the velocity at go/completion has neighbours on both sides.
POSE_MARGIN_NS = 1_000_000_000
# Bins of log time over which the clock offset of the poses' own timestamps is estimated.
OFFSET_BIN_NS = 10_000_000_000
# Above this share of non-advancing pose timestamps they are not trusted.
MAX_STUCK_STAMPS = 0.01
# A stored TLX score may differ this much from the recomputed one (rounding) without comment.
SCORE_TOLERANCE = 0.01


class DataError(ValueError):
    """A field that cannot be read; the message names the file, the line and the field."""


@dataclass(frozen=True)
class Trajectory:
    """CMO poses in the world frame: t_ns (server monotonic ns), x, y (m), yaw (rad)."""

    t_ns: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray

    def __post_init__(self) -> None:
        check_trajectory(self.t_ns, self.x, self.y, self.yaw)
        for a in (self.t_ns, self.x, self.y, self.yaw):
            a.setflags(write=False)

    def __len__(self) -> int:
        return len(self.t_ns)

    def between(self, start_ns: int, end_ns: int) -> Trajectory:
        """The samples with start_ns <= t <= end_ns."""
        i = int(np.searchsorted(self.t_ns, start_ns, side="left"))
        j = int(np.searchsorted(self.t_ns, end_ns, side="right"))
        return Trajectory(self.t_ns[i:j].copy(), self.x[i:j].copy(), self.y[i:j].copy(), self.yaw[i:j].copy())


@dataclass(frozen=True)
class TrialRecord:
    """One attempt at one task. Aborted attempts are kept (and counted) but give no metrics."""

    participant_id: str
    session_id: str
    set_index: int
    condition: str
    counts_for_analysis: bool
    task: str
    attempt: int
    status: str  # "completed" | "aborted"
    go_ns: int | None
    completed_ns: int | None
    goal_x: float
    goal_y: float
    goal_yaw: float
    start_x: float | None  # the planned start: the previous task's goal, the workspace centre for the first
    start_y: float | None
    trajectory: Trajectory | None = field(default=None, compare=False)


@dataclass(frozen=True)
class TlxRecord:
    """One NASA-TLX administration: the six ratings, the pairwise weights if collected, the stored scores."""

    participant_id: str
    session_id: str
    set_index: int
    condition: str
    ratings: Mapping[str, int]
    weighted: bool
    weights: Mapping[str, int] | None
    raw_score: float | None
    weighted_score: float | None


@dataclass(frozen=True)
class SurveyAnswer:
    """One answer to one survey item, with the anchors the participant saw."""

    participant_id: str
    session_id: str
    questionnaire: str  # "pre" | "post"
    item_id: str
    scale: str  # "semantic_differential_7" | "likert_5"
    value: int
    anchor_low: str
    anchor_high: str


@dataclass(frozen=True)
class SessionData:
    """Everything the analysis reads from one session folder, and what it could not read."""

    path: Path
    session_id: str
    participant_ids: tuple[str, ...]
    trials: tuple[TrialRecord, ...]
    tlx: tuple[TlxRecord, ...]
    survey: tuple[SurveyAnswer, ...]
    plan: Mapping[str, Any] | None
    manifest: Mapping[str, Any] | None
    pose_count: int
    problems: tuple[str, ...]

    @property
    def usable(self) -> bool:
        """True when at least one record could be read."""
        return bool(self.trials or self.tlx or self.survey)


# ----------------------------------------------------------------------------------- fields


def _int(raw: str, where: str) -> int:
    try:
        return int(raw.strip())
    except ValueError:
        raise DataError(f"{where}: {raw!r} is not an integer") from None


def _opt_int(raw: str, where: str) -> int | None:
    return None if raw.strip() == "" else _int(raw, where)


def _float(raw: str, where: str) -> float:
    try:
        v = float(raw.strip())
    except ValueError:
        raise DataError(f"{where}: {raw!r} is not a number") from None
    if not np.isfinite(v):
        raise DataError(f"{where}: {raw!r} is not a finite number")
    return v


def _opt_float(raw: str, where: str) -> float | None:
    return None if raw.strip() == "" else _float(raw, where)


def _bool(raw: str, where: str) -> bool:
    v = raw.strip().lower()
    if v in ("true", "1", "yes"):
        return True
    if v in ("false", "0", "no"):
        return False
    raise DataError(f"{where}: {raw!r} is not a boolean (true/false)")


def _choice(raw: str, allowed: Iterable[str], where: str) -> str:
    v = raw.strip()
    if v not in allowed:
        raise DataError(f"{where}: {raw!r} is not one of {list(allowed)}")
    return v


def _text(raw: str, where: str) -> str:
    v = raw.strip()
    if not v:
        raise DataError(f"{where}: empty")
    return v


# ----------------------------------------------------------------------------------- tables


def _read_table(
    path: Path, rel: str, columns: tuple[str, ...], parse: Callable[[Mapping[str, str], str], Any], problems: list[str]
) -> list[Any]:
    """Parse every row of one CSV; a missing file or column skips the table, a bad row skips the row."""
    if not path.exists():
        problems.append(f"{rel}: missing, skipped")
        return []
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            missing = [c for c in columns if c not in (reader.fieldnames or [])]
            if missing:
                problems.append(f"{rel}: missing column(s) {missing}, table skipped")
                return []
            out = []
            for row in reader:
                where = f"{rel} line {reader.line_num}"
                if None in row or any(row[c] is None for c in columns):
                    problems.append(f"{where}: wrong number of fields, row skipped")
                    continue
                try:
                    out.append(parse(row, where))
                except (DataError, TlxError) as exc:
                    msg = str(exc) if str(exc).startswith(where) else f"{where}: {exc}"
                    problems.append(f"{msg}, row skipped")
            return out
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        problems.append(f"{rel}: unreadable ({exc}), table skipped")
        return []


def parse_trial_row(row: Mapping[str, str], where: str) -> TrialRecord:
    """One trials.csv row; an aborted attempt may lack its go and completion times."""
    f = lambda c: f"{where} field {c}"  # noqa: E731
    status = _choice(row["status"], TRIAL_STATUSES, f("status"))
    go_ns = _opt_int(row["go_ns"], f("go_ns"))
    completed_ns = _opt_int(row["completed_ns"], f("completed_ns"))
    if status == "completed":
        if go_ns is None or completed_ns is None:
            raise DataError(f"{where}: a completed trial needs go_ns and completed_ns")
        if completed_ns <= go_ns:
            raise DataError(f"{f('completed_ns')}: {completed_ns} is not after go_ns {go_ns}")
    return TrialRecord(
        participant_id=_text(row["participant_id"], f("participant_id")),
        session_id=_text(row["session_id"], f("session_id")),
        set_index=_int(row["set_index"], f("set_index")),
        condition=_text(row["condition"], f("condition")),
        counts_for_analysis=_bool(row["counts_for_analysis"], f("counts_for_analysis")),
        task=_text(row["task"], f("task")),
        attempt=_int(row["attempt"], f("attempt")),
        status=status,
        go_ns=go_ns,
        completed_ns=completed_ns,
        goal_x=_float(row["goal_x"], f("goal_x")),
        goal_y=_float(row["goal_y"], f("goal_y")),
        goal_yaw=_float(row["goal_yaw"], f("goal_yaw")),
        start_x=_opt_float(row["start_x"], f("start_x")),
        start_y=_opt_float(row["start_y"], f("start_y")),
    )


def parse_tlx_row(row: Mapping[str, str], where: str) -> TlxRecord:
    """One tlx.csv row, validated with experiment_server.tlx (ratings on the 0-100/5 grid, weights from 15 picks)."""
    f = lambda c: f"{where} field {c}"  # noqa: E731
    ratings = validate_ratings({s: _int(row[s], f(s)) for s in SUBSCALES})
    weighted = _bool(row["weighted"], f("weighted"))
    weights = None
    if weighted:
        try:
            raw = json.loads(row["weights"])
        except json.JSONDecodeError as exc:
            raise DataError(f"{f('weights')}: not JSON ({exc.msg})") from None
        if not isinstance(raw, dict):
            raise DataError(f"{f('weights')}: expected a JSON object of the six weights")
        try:
            weights = MappingProxyType(validate_weights(raw))
        except TlxError as exc:
            raise DataError(f"{f('weights')}: {exc}") from None
    return TlxRecord(
        participant_id=_text(row["participant_id"], f("participant_id")),
        session_id=_text(row["session_id"], f("session_id")),
        set_index=_int(row["set_index"], f("set_index")),
        condition=_text(row["condition"], f("condition")),
        ratings=MappingProxyType(ratings),
        weighted=weighted,
        weights=weights,
        raw_score=_opt_float(row["raw_score"], f("raw_score")),
        weighted_score=_opt_float(row["weighted_score"], f("weighted_score")),
    )


def parse_survey_row(row: Mapping[str, str], where: str) -> SurveyAnswer:
    """One survey_answers.csv row; the value must lie on its scale."""
    f = lambda c: f"{where} field {c}"  # noqa: E731
    scale = _choice(row["scale"], SCALES, f("scale"))
    value = _int(row["value"], f("value"))
    lo, hi = SCALES[scale]
    if not lo <= value <= hi:
        raise DataError(f"{f('value')}: {value} is outside {lo}..{hi} of {scale}")
    return SurveyAnswer(
        participant_id=_text(row["participant_id"], f("participant_id")),
        session_id=_text(row["session_id"], f("session_id")),
        questionnaire=_choice(row["questionnaire"], QUESTIONNAIRES, f("questionnaire")),
        item_id=_text(row["item_id"], f("item_id")),
        scale=scale,
        value=value,
        anchor_low=row["anchor_low"].strip(),
        anchor_high=row["anchor_high"].strip(),
    )


def _read_json(path: Path, rel: str, problems: list[str]) -> dict[str, Any] | None:
    if not path.exists():
        problems.append(f"{rel}: missing")
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        problems.append(f"{rel}: unreadable ({exc}), ignored")
        return None
    if not isinstance(data, dict):
        problems.append(f"{rel}: not a JSON object, ignored")
        return None
    return data


# ----------------------------------------------------------------------------------- MCAP


def _merge_windows(windows: Iterable[tuple[int, int]]) -> tuple[list[int], list[int]]:
    """Sorted, non-overlapping [start, end] intervals as two lists (for bisect)."""
    starts: list[int] = []
    ends: list[int] = []
    for s, e in sorted(windows):
        if starts and s <= ends[-1]:
            ends[-1] = max(ends[-1], e)
        else:
            starts.append(s)
            ends.append(e)
    return starts, ends


_RECORD_HEADER = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_bytes(chunk: Chunk) -> bytes:
    """The chunk's records, decompressed and checked against its CRC (when it has one)."""
    if chunk.compression == "zstd":
        raw = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame  # a dependency of mcap; imported only for lz4 files

        raw = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        raw = chunk.data
    else:
        raise UnsupportedCompressionError(chunk.compression)
    if chunk.uncompressed_crc and zlib.crc32(raw) != chunk.uncompressed_crc:
        raise CRCValidationError(chunk.uncompressed_crc, zlib.crc32(raw), chunk)
    return raw


def read_cmo_poses(
    path: Path, windows: Iterable[tuple[int, int]] | None = None, problems: list[str] | None = None
) -> Trajectory:
    """Every /cmo_pose sample (by MCAP log time) inside the windows, or all of them.

    The file is read linearly with StreamReader so that a recording whose writer was killed
    still gives everything up to the damage; what was lost is said in `problems`. Chunks are
    split into records here rather than by mcap's reader: only the message header is unpacked,
    and only pose messages inside a window are JSON-decoded (half the time of the library's
    per-record objects on a session file).
    """
    problems = [] if problems is None else problems
    starts, ends = _merge_windows(windows) if windows is not None else ([], [])
    t: list[int] = []
    stamps: list[int] = []
    xs: list[float] = []
    ys: list[float] = []
    yaws: list[float] = []
    pose_channels: set[int] = set()
    bad: Counter[str] = Counter()

    def take(lt: int, blob: bytes) -> None:
        if windows is not None:
            k = bisect.bisect_right(starts, lt) - 1
            if k < 0 or lt > ends[k]:
                return
        try:
            env = json.loads(blob.decode("utf-8"))
            if env.get("type") != "cmo_pose":
                bad["not a cmo_pose envelope"] += 1
                return
            payload = env["payload"]
            if payload.get("frame_id") != WORLD_FRAME:
                bad[f"frame_id {payload.get('frame_id')!r} is not {WORLD_FRAME!r}"] += 1
                return
            pos = payload["pose"]["position"]
            x, y = float(pos["x"]), float(pos["y"])
            yaw = quaternion_yaw(payload["pose"]["orientation"])
            sampled = stamp_ns(payload["timestamp"])
        except (ValueError, KeyError, TypeError, AttributeError):
            bad["undecodable JSON payload"] += 1
            return
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            bad["non-finite pose"] += 1
            return
        t.append(lt)
        stamps.append(sampled)
        xs.append(x)
        ys.append(y)
        yaws.append(yaw)

    def channel(c: Channel) -> None:
        if c.topic == CMO_POSE_TOPIC:
            pose_channels.add(c.id)

    try:
        for record in StreamReader(str(path), emit_chunks=True).records:
            if isinstance(record, Chunk):
                raw = _chunk_bytes(record)
                off, size = 0, len(raw)
                while off < size:
                    opcode, length = _RECORD_HEADER.unpack_from(raw, off)
                    body, off = off + _RECORD_HEADER.size, off + _RECORD_HEADER.size + length
                    if off > size:
                        raise McapError(f"a record runs past the end of its chunk ({off} > {size} bytes)")
                    if opcode == Opcode.MESSAGE:
                        ch, _seq, lt, _pub = _MESSAGE_HEADER.unpack_from(raw, body)
                        if ch in pose_channels:
                            take(lt, raw[body + _MESSAGE_HEADER.size : off])
                    elif opcode == Opcode.CHANNEL:
                        channel(Channel.read(ReadDataStream(io.BytesIO(raw[body:off]))))
            elif isinstance(record, Message):  # an unchunked file
                if record.channel_id in pose_channels:
                    take(record.log_time, record.data)
            elif isinstance(record, Channel):
                channel(record)
    except (McapError, CRCValidationError, zstandard.ZstdError, struct.error, EOFError) as exc:
        last = f"; last pose kept at log time {t[-1]} ns" if t else ""
        problems.append(
            f"{path.name}: truncated or corrupt ({type(exc).__name__}: {exc}); "
            f"kept the {len(t)} pose samples read before the damage{last}"
        )
    except OSError as exc:
        problems.append(f"{path.name}: unreadable ({exc}); no poses")
    for reason, n in sorted(bad.items()):
        problems.append(f"{path.name}: {n} {CMO_POSE_TOPIC} message(s) skipped: {reason}")
    return _to_trajectory(t, stamps, xs, ys, yaws, path.name, problems)


def sample_times(log_ns: np.ndarray, sampled_ns: np.ndarray, bin_ns: int = OFFSET_BIN_NS) -> np.ndarray:
    """When each pose was sampled, on the log clock (the clock of go_ns and completed_ns).

    The recorder logs forwarded poses in bursts (tens of microseconds apart, then tens of
    milliseconds of nothing), so log times are fine for placing a pose against go and
    completion but useless for velocities. The pose's own timestamp keeps the sampling rhythm
    but is on the sender's clock. log - sampled = clock offset + delay, and the delay is never
    negative, so the smallest value in each `bin_ns` of log time estimates the offset (the
    minimum-delay sample, as NTP does); it is interpolated between bins to follow drift.
    """
    log_ns = np.asarray(log_ns, dtype=np.int64)
    sampled_ns = np.asarray(sampled_ns, dtype=np.int64)
    if len(log_ns) == 0:
        return log_ns.copy()
    diff = log_ns - sampled_ns
    bins = (log_ns - log_ns.min()) // bin_ns
    order = np.lexsort((diff, bins))
    _, first = np.unique(bins[order], return_index=True)
    best = order[first]  # the minimum-delay sample of each bin
    ref_t, ref_d = log_ns[best[0]], diff[best[0]]
    offset = np.interp((log_ns - ref_t).astype(np.float64), (log_ns[best] - ref_t).astype(np.float64),
                       (diff[best] - ref_d).astype(np.float64))  # fmt: skip
    return sampled_ns + ref_d + np.round(offset).astype(np.int64)


def _to_trajectory(
    log: list[int], stamps: list[int], xs: list[float], ys: list[float], yaws: list[float], name: str,
    problems: list[str],
) -> Trajectory:
    """Put the poses on sample times (log clock), in order, dropping repeated times and saying how many.

    Falls back to the log times when the poses' own timestamps do not advance (a sender that
    does not fill them in), and says so, since velocities from bursty log times are noise.
    """
    la = np.asarray(log, dtype=np.int64)
    sa = np.asarray(stamps, dtype=np.int64)
    by_log = np.argsort(la, kind="stable")
    stuck = int(np.sum(np.diff(sa[by_log]) <= 0))
    if len(la) > 1 and stuck > MAX_STUCK_STAMPS * (len(la) - 1):
        problems.append(f"{name}: {stuck} of {len(la) - 1} {CMO_POSE_TOPIC} pose timestamps do not advance; "
                        "timing poses by MCAP log time instead (velocities will be noisy)")  # fmt: skip
        ta = la
    else:
        ta = sample_times(la, sa)
    order = np.argsort(ta, kind="stable")
    ta = ta[order]
    keep = np.ones(len(ta), dtype=bool)
    keep[1:] = np.diff(ta) > 0
    if not keep.all():
        problems.append(f"{name}: {int((~keep).sum())} {CMO_POSE_TOPIC} sample(s) with a repeated time dropped")
    idx = order[keep]
    return Trajectory(
        ta[keep],
        np.asarray(xs, dtype=np.float64)[idx],
        np.asarray(ys, dtype=np.float64)[idx],
        np.unwrap(np.asarray(yaws, dtype=np.float64)[idx]),
    )


# ----------------------------------------------------------------------------------- sessions


def is_session_dir(path: Path) -> bool:
    """A folder with any of the session files is a session (possibly an incomplete one)."""
    return path.is_dir() and any((path / p).exists() for p in (TRIALS_CSV, SESSION_MCAP, MANIFEST_JSON))


def find_sessions(paths: Iterable[str | Path]) -> tuple[list[Path], list[str]]:
    """Session folders named directly or found anywhere below the given folders, and what was not one."""
    found: list[Path] = []
    notes: list[str] = []
    for p in map(Path, paths):
        if not p.exists():
            notes.append(f"{p}: does not exist, skipped")
        elif is_session_dir(p):
            found.append(p)
        elif p.is_dir():
            below = []
            for root, dirs, _files in os.walk(p):
                r = Path(root)
                if is_session_dir(r):
                    below.append(r)
                    dirs.clear()
                else:
                    dirs.sort()
            if not below:
                notes.append(f"{p}: no session folder found (a session folder has {TRIALS_CSV} or {SESSION_MCAP})")
            found.extend(sorted(below))
        else:
            notes.append(f"{p}: not a folder, skipped")
    unique = list(dict.fromkeys(q.resolve() for q in found))
    return unique, notes


def load_session(path: str | Path, wants_poses: Callable[[TrialRecord], bool] | None = None) -> SessionData:
    """Read one session folder; trajectories are attached to the completed trials `wants_poses` picks (all by default).

    Only the poses around those trials are decoded, so analysing the sets marked for the
    analysis does not pay for the others.
    """
    root = Path(path)
    problems: list[str] = []
    trials = _read_table(root / TRIALS_CSV, TRIALS_CSV, TRIAL_COLUMNS, parse_trial_row, problems)
    tlx = _read_table(root / TLX_CSV, TLX_CSV, TLX_COLUMNS, parse_tlx_row, problems)
    survey = _read_table(root / SURVEY_CSV, SURVEY_CSV, SURVEY_COLUMNS, parse_survey_row, problems)
    plan = _read_json(root / PLAN_JSON, PLAN_JSON, problems)
    manifest = _read_json(root / MANIFEST_JSON, MANIFEST_JSON, problems)
    for rec in tlx:
        _check_stored_scores(rec, problems)

    pose_count = 0
    done = [tr for tr in trials if tr.status == "completed" and (wants_poses is None or wants_poses(tr))]
    if done:
        mcap_path = root / SESSION_MCAP
        if mcap_path.exists():
            windows = [(tr.go_ns - POSE_MARGIN_NS, tr.completed_ns + POSE_MARGIN_NS) for tr in done]
            poses = read_cmo_poses(mcap_path, windows, problems)
            pose_count = len(poses)
            wanted = {id(tr) for tr in done}
            trials = [_attach(tr, poses) if id(tr) in wanted else tr for tr in trials]
        else:
            problems.append(f"{SESSION_MCAP}: missing, so no path lengths or velocities (completion times kept)")

    ids = {r.session_id for r in (*trials, *tlx, *survey)}
    if len(ids) > 1:
        problems.append(f"rows name {len(ids)} session ids {sorted(ids)} in one folder")
    session_id = (manifest or {}).get("session_id") or (sorted(ids)[0] if ids else root.name)
    participants = tuple(sorted({r.participant_id for r in (*trials, *tlx, *survey)}))
    return SessionData(
        path=root,
        session_id=str(session_id),
        participant_ids=participants,
        trials=tuple(trials),
        tlx=tuple(tlx),
        survey=tuple(survey),
        plan=MappingProxyType(plan) if plan is not None else None,
        manifest=MappingProxyType(manifest) if manifest is not None else None,
        pose_count=pose_count,
        problems=tuple(problems),
    )


def _attach(tr: TrialRecord, poses: Trajectory) -> TrialRecord:
    if tr.status != "completed" or tr.go_ns is None or tr.completed_ns is None:
        return tr
    window = poses.between(tr.go_ns - POSE_MARGIN_NS, tr.completed_ns + POSE_MARGIN_NS)
    return replace(tr, trajectory=window)


def _check_stored_scores(rec: TlxRecord, problems: list[str]) -> None:
    """Say when a stored score disagrees with the one recomputed from the stored inputs."""
    where = f"{TLX_CSV} set {rec.set_index}"
    if rec.raw_score is not None and abs(rec.raw_score - raw_tlx(rec.ratings)) > SCORE_TOLERANCE:
        problems.append(f"{where}: stored raw_score {rec.raw_score} differs from {raw_tlx(rec.ratings):.2f} recomputed; using the recomputed one")
    if rec.weights is not None and rec.weighted_score is not None:
        w = weighted_tlx(rec.ratings, rec.weights)
        if abs(rec.weighted_score - w) > SCORE_TOLERANCE:
            problems.append(f"{where}: stored weighted_score {rec.weighted_score} differs from {w:.2f} recomputed; using the recomputed one")


# ----------------------------------------------------------------------------------- reference


REFERENCE_METRICS = ("completion_time_s", "scaled_path_length", "path_length_m")


def load_reference(path: str | Path) -> dict[str, dict[str, list[float]]]:
    """An imported table of trials (e.g. the human-human study): metric -> task -> values.

    Needs a `task` column and at least one of REFERENCE_METRICS; an empty cell is a trial
    without that metric. Unlike a session, a bad reference row is an error (DataError naming
    the line and field): silently dropping rows would change the comparison.
    """
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            fields = reader.fieldnames or []
            metrics = [m for m in REFERENCE_METRICS if m in fields]
            if "task" not in fields or not metrics:
                raise DataError(
                    f"{p}: needs a 'task' column and at least one of {list(REFERENCE_METRICS)}; found {fields}"
                )
            out: dict[str, dict[str, list[float]]] = {m: {} for m in metrics}
            for row in reader:
                where = f"{p} line {reader.line_num}"
                if None in row or any(row[c] is None for c in ("task", *metrics)):
                    raise DataError(f"{where}: wrong number of fields")
                task = _text(row["task"], f"{where} field task")
                for m in metrics:
                    v = _opt_float(row[m], f"{where} field {m}")
                    if v is not None:
                        out[m].setdefault(task, []).append(v)
    except OSError as exc:
        raise DataError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"{p}: not a readable CSV ({exc})") from None
    if not any(out.values()):
        raise DataError(f"{p}: no trials")
    return out


__all__ = [
    "CMO_POSE_TOPIC",
    "DataError",
    "SessionData",
    "SurveyAnswer",
    "TlxRecord",
    "Trajectory",
    "TrialRecord",
    "find_sessions",
    "load_reference",
    "is_session_dir",
    "load_session",
    "read_cmo_poses",
]
