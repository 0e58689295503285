"""Other instruments' streams on the trials' time axis: an XDF file (LabRecorder) cut per trial.

`comanip analyze SESSION --xdf FILE.xdf --out DIR` writes, beside DIR/tables/trials.csv, one
`xdf_<stream>.csv` per stream of the file (eye tracker, EMG, ...): every sample that falls inside
an attempt (from "go" to its completion, or to its end if aborted), with the attempt's keys, the
time since go and the sample's channels under their labels; and `xdf_streams.csv`, one row per
stream and session saying how its clock was mapped and how many samples landed in trials.

**The clock mapping.** pyxdf puts every stream on the recording PC's LSL clock (its clock-offset
measurements). The session's own marker stream (`comanip.markers` with this session's id in its
description) is in the file too, when LabRecorder recorded it: each marker names the MCAP message
whose log time it carries, so `xdf time - log time` of every marker is the offset between the two
clocks, and its median is used (`method = markers`; its spread is reported). Without the markers
(LabRecorder did not record them), the offset the MCAP recorded when the outlets opened is used
(`method = recorded offset`): right only if LabRecorder ran on the server's PC.
"""

from __future__ import annotations

import csv
import json
import re
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MARKER_STREAM = "comanip.markers"
MARKER_SOURCES = ("/session/session_event", "/session/operator_action", "/task_goal")
STREAMS_CSV = "xdf_streams.csv"


class XdfError(ValueError):
    """The XDF file cannot be used for these sessions (said in one line)."""


@dataclass(frozen=True)
class Attempt:
    session_id: str
    set_index: int
    task_index: int
    task: str
    attempt: int
    condition: str
    status: str
    start_ns: int
    end_ns: int


@dataclass(frozen=True)
class ClockMap:
    """session ns = (xdf s - offset_s) * 1e9."""

    offset_s: float
    method: str
    markers: int = 0
    spread_ms: float | None = None

    def session_ns(self, xdf_s: np.ndarray) -> np.ndarray:
        return np.rint((np.asarray(xdf_s, dtype=np.float64) - self.offset_s) * 1e9).astype(np.int64)


def _desc_value(info: dict[str, Any], *path: str) -> str | None:
    node: Any = info.get("desc")
    for key in path:
        if not isinstance(node, list) or not node or not isinstance(node[0], dict) or key not in node[0]:
            return None
        node = node[0][key]
    return node[0] if isinstance(node, list) and node and isinstance(node[0], str) else None


def _name(stream: dict[str, Any]) -> str:
    return str(stream["info"]["name"][0])


def read_attempts(session_dir: Path) -> list[Attempt]:
    """The attempts of tables/trials.csv with their windows: go to completion (or to the end if aborted)."""
    path = session_dir / "tables" / "trials.csv"
    out = []
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            end = row.get("completed_ns") or row.get("ended_ns")
            if not row.get("go_ns") or not end:
                continue
            out.append(Attempt(row["session_id"], int(row["set_index"]), int(row["task_index"]), row["task"],
                               int(row["attempt"]), row["condition"], row["status"], int(row["go_ns"]), int(end)))
    return out


def read_mcap_clock(mcap_path: Path) -> tuple[dict[tuple[str, int], int], list[int]]:
    """{(topic, envelope seq): log time} of the messages markers name (unique ones), and the LSL offsets recorded."""
    from mcap.reader import NonSeekingReader, SeekingReader

    seen: dict[tuple[str, int], int] = {}
    twice: set[tuple[str, int]] = set()
    offsets: list[int] = []
    with open(mcap_path, "rb") as f:
        try:
            messages = list(SeekingReader(f).iter_messages(topics=[*MARKER_SOURCES, "/clock_offset"]))
        except Exception:  # noqa: BLE001 - a killed recorder's file has no summary: read it front to back
            f.seek(0)
            messages = [m for m in NonSeekingReader(f).iter_messages()
                        if m[1].topic in (*MARKER_SOURCES, "/clock_offset")]
    for _, channel, message in messages:
        env = json.loads(message.data)
        if channel.topic == "/clock_offset":
            if env["payload"].get("peer") == "lsl":
                offsets.append(int(env["payload"]["offset_ns"]))
            continue
        key = (channel.topic, int(env["seq"]))
        if key in seen:
            twice.add(key)  # a resumed session's parts restart their counters: ambiguous, not used
        seen[key] = message.log_time
    for key in twice:
        seen.pop(key, None)
    return seen, offsets


def clock_map(session_id: str, streams: Sequence[dict[str, Any]], log_times: dict[tuple[str, int], int],
              recorded_offsets: Sequence[int]) -> ClockMap:
    """How this session's clock maps onto the file's (see the module docstring)."""
    diffs = []
    for s in streams:
        if _name(s) != MARKER_STREAM or _desc_value(s["info"], "comanip", "session_id") != session_id:
            continue
        for sample, ts in zip(s["time_series"], s["time_stamps"]):
            try:
                marker = json.loads(sample[0])
                log_time = log_times[(marker["topic"], int(marker["seq"]))]
            except (ValueError, KeyError, TypeError, IndexError):
                continue
            diffs.append(float(ts) - log_time / 1e9)
    if diffs:
        offset = statistics.median(diffs)
        spread = (max(diffs) - min(diffs)) * 1e3
        return ClockMap(offset, "markers", len(diffs), round(spread, 3))
    if recorded_offsets:
        if len(set(recorded_offsets)) > 1:
            raise XdfError(f"session {session_id}: the XDF file has none of its markers, and the session was run "
                           f"{len(recorded_offsets)} times with different LSL clock offsets; record comanip.markers "
                           "with LabRecorder to map the clocks")
        return ClockMap(recorded_offsets[0] / 1e9, "recorded offset")
    raise XdfError(f"session {session_id}: the XDF file has none of its markers and its MCAP no LSL clock offset "
                   "(was it served with LSL on?)")


def _columns(stream: dict[str, Any]) -> list[str]:
    info = stream["info"]
    n = int(info["channel_count"][0])
    labels: list[str] = []
    try:
        for ch in info["desc"][0]["channels"][0]["channel"]:
            labels.append(str(ch["label"][0]))
    except (KeyError, IndexError, TypeError):
        labels = []
    if len(labels) != n or len(set(labels)) != n:
        labels = [f"ch{i}" for i in range(n)]
    return labels


def _file_name(name: str, used: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_.") or "stream"
    candidate, n = base, 2
    while candidate in used:
        candidate, n = f"{base}_{n}", n + 1
    used.add(candidate)
    return f"xdf_{candidate}.csv"


def cut(streams: Sequence[dict[str, Any]], sessions: Iterable[tuple[str, ClockMap, list[Attempt]]],
        out_dir: Path) -> list[Path]:
    """Write each stream's samples inside the attempts, and the summary; the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sessions = list(sessions)
    used: set[str] = set()
    written: list[Path] = []
    summary: list[list[Any]] = []
    for stream in streams:
        name = _name(stream)
        if name == MARKER_STREAM:
            continue  # the session's own markers: trials.csv already says all of it
        stamps = np.asarray(stream["time_stamps"], dtype=np.float64)
        series = stream["time_series"]
        labels = _columns(stream)
        path = out_dir / _file_name(name, used)
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["session_id", "set_index", "task_index", "task", "attempt", "condition", "status",
                        "t_from_go_s", "xdf_time_s", *labels])
            for session_id, cmap, attempts in sessions:
                t_ns = cmap.session_ns(stamps) if len(stamps) else np.zeros(0, dtype=np.int64)
                order = np.argsort(t_ns, kind="stable")
                sorted_t = t_ns[order]
                inside = 0
                for a in attempts:
                    lo = int(np.searchsorted(sorted_t, a.start_ns, side="left"))
                    hi = int(np.searchsorted(sorted_t, a.end_ns, side="right"))
                    for i in order[lo:hi]:
                        values = series[i]
                        w.writerow([a.session_id, a.set_index, a.task_index, a.task, a.attempt, a.condition,
                                    a.status, f"{(t_ns[i] - a.start_ns) / 1e9:.6f}", f"{stamps[i]:.6f}",
                                    *[v if isinstance(v, str) else f"{float(v):.9g}" for v in values]])
                    inside += hi - lo
                summary.append([name, stream["info"]["type"][0], len(labels), len(stamps), session_id, inside,
                                cmap.method, cmap.markers, "" if cmap.spread_ms is None else cmap.spread_ms,
                                f"{cmap.offset_s:.9f}", path.name])
        written.append(path)
    spath = out_dir / STREAMS_CSV
    with open(spath, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["stream", "type", "channels", "samples", "session_id", "samples_in_trials", "method",
                    "markers_used", "marker_spread_ms", "offset_s", "file"])
        w.writerows(summary)
    written.append(spath)
    return written


def cut_xdf(xdf_path: Path, session_dirs: Sequence[Path], out_dir: Path) -> list[Path]:
    """`comanip analyze --xdf`: read the file, map each session's clock, write the per-trial cuts."""
    import pyxdf

    try:
        streams, _header = pyxdf.load_xdf(str(xdf_path))
    except (OSError, ValueError, EOFError) as exc:
        raise XdfError(f"{xdf_path}: cannot read it as XDF: {exc}") from None
    sessions = []
    for d in session_dirs:
        log_times, offsets = read_mcap_clock(d / "session.mcap")
        sessions.append((d.name, clock_map(d.name, streams, log_times, offsets), read_attempts(d)))
    return cut(streams, sessions, out_dir)
