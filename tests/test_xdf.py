"""`comanip analyze --xdf`: XDF files written here chunk by chunk as LabRecorder writes them (the XDF
1.0 layout), read back by pyxdf, mapped onto a session's clock and cut per trial.

The end-to-end case (a real demo session's LSL streams, recorded into an XDF with an instrument of
its own on a shifted clock) is in tests/test_lsl.py.
"""

from __future__ import annotations

import csv
import json
import struct
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import pyxdf
import pytest

from analysis.xdf import Attempt, ClockMap, XdfError, clock_map, cut

_FORMATS = {"double64": "<d", "float32": "<f"}


def _chunk(tag: int, content: bytes) -> bytes:
    body = struct.pack("<H", tag) + content
    return b"\x08" + struct.pack("<Q", len(body)) + body


def _varlen(n: int) -> bytes:
    return b"\x08" + struct.pack("<Q", n)


def stream_xml(name: str, kind: str, labels: list[str], srate: float, fmt: str, desc: str = "") -> str:
    chans = "".join(f"<channel><label>{escape(label)}</label></channel>" for label in labels)
    return (f'<?xml version="1.0"?><info><name>{escape(name)}</name><type>{escape(kind)}</type>'
            f"<channel_count>{len(labels)}</channel_count><nominal_srate>{srate}</nominal_srate>"
            f"<channel_format>{fmt}</channel_format><created_at>0</created_at>"
            f"<desc>{desc}<channels>{chans}</channels></desc></info>")


def write_xdf(path: Path, streams: list[dict]) -> None:
    """XDF 1.0: the magic, a file header, then per stream a header, its samples, a clock offset, a footer.
    Each stream: `xml` (its <info>), `fmt`, `stamps` (s) and `samples` (a list per sample)."""
    out = [b"XDF:", _chunk(1, b'<?xml version="1.0"?><info><version>1.0</version></info>')]
    for sid, s in enumerate(streams, start=1):
        out.append(_chunk(2, struct.pack("<I", sid) + s["xml"].encode()))
        body = bytearray(struct.pack("<I", sid) + _varlen(len(s["stamps"])))
        for t, sample in zip(s["stamps"], s["samples"]):
            body += b"\x08" + struct.pack("<d", t)
            for v in sample:
                if s["fmt"] == "string":
                    data = v.encode()
                    body += _varlen(len(data)) + data
                else:
                    body += struct.pack(_FORMATS[s["fmt"]], v)
        out.append(_chunk(3, bytes(body)))
        t_end = s["stamps"][-1] if len(s["stamps"]) else 0.0
        out.append(_chunk(4, struct.pack("<Idd", sid, t_end, 0.0)))  # the recorder's offset to this stream: none
        footer = f'<?xml version="1.0"?><info><first_timestamp>{s["stamps"][0] if len(s["stamps"]) else 0}' \
                 f"</first_timestamp><sample_count>{len(s['stamps'])}</sample_count></info>"
        out.append(_chunk(6, struct.pack("<I", sid) + footer.encode()))
    path.write_bytes(b"".join(out))


def _marker_stream(session_id: str, stamps: list[float], refs: list[tuple[str, int]]) -> dict:
    desc = f"<comanip><session_id>{session_id}</session_id></comanip>"
    return {"xml": stream_xml("comanip.markers", "Markers", ["marker"], 0, "string", desc), "fmt": "string",
            "stamps": stamps, "samples": [[json.dumps({"event": "x", "topic": t, "seq": s})] for t, s in refs]}


def test_a_written_xdf_reads_back_with_pyxdf(tmp_path: Path) -> None:
    eye = {"xml": stream_xml("Gaze", "Gaze", ["gx", "gy"], 100.0, "double64"), "fmt": "double64",
           "stamps": [10.0 + i / 100 for i in range(50)], "samples": [[i, -i] for i in range(50)]}
    write_xdf(tmp_path / "f.xdf", [eye, _marker_stream("S-1", [10.5], [("/task_goal", 3)])])
    streams, _ = pyxdf.load_xdf(str(tmp_path / "f.xdf"))
    by_name = {s["info"]["name"][0]: s for s in streams}
    assert by_name["Gaze"]["time_series"].shape == (50, 2)
    assert by_name["Gaze"]["time_stamps"][0] == pytest.approx(10.0)
    assert json.loads(by_name["comanip.markers"]["time_series"][0][0])["seq"] == 3


def test_the_session_clock_comes_from_its_markers_else_the_recorded_offset(tmp_path: Path) -> None:
    log_times = {("/task_goal", 1): 5_000_000_000, ("/session/session_event", 2): 6_000_000_000}
    shift = 1234.5  # the recording PC's clock ahead of the server's
    write_xdf(tmp_path / "f.xdf", [
        _marker_stream("S-1", [5.0 + shift + 0.0004, 6.0 + shift - 0.0002], list(log_times)),
        _marker_stream("S-other", [1.0], [("/task_goal", 1)])])
    streams, _ = pyxdf.load_xdf(str(tmp_path / "f.xdf"))
    m = clock_map("S-1", streams, log_times, recorded_offsets=[0])
    assert m.method == "markers" and m.markers == 2 and m.offset_s == pytest.approx(shift + 0.0001, abs=1e-6)
    assert m.spread_ms == pytest.approx(0.6, abs=1e-3)
    fallback = clock_map("S-2", streams, {}, recorded_offsets=[-2_000_000_000])
    assert (fallback.method, fallback.offset_s) == ("recorded offset", -2.0)
    with pytest.raises(XdfError, match="none of its markers"):
        clock_map("S-3", streams, {}, recorded_offsets=[])


def test_each_stream_is_cut_per_attempt_on_the_session_clock(tmp_path: Path) -> None:
    offset = 100.0
    attempts = [Attempt("S-1", 0, 0, "t_x+", 1, "B", "completed", 2_000_000_000, 3_000_000_000),
                Attempt("S-1", 0, 1, "t_y+", 1, "B", "aborted", 4_000_000_000, 4_500_000_000)]
    t = np.arange(0.0, 6.0, 0.01) + offset  # 100 Hz from session time 0 to 6 s
    eye = {"info": {"name": ["Eye tracker"], "type": ["Gaze"], "channel_count": ["1"],
                    "desc": [{"channels": [{"channel": [{"label": ["pupil_mm"]}]}]}]},
           "time_stamps": t, "time_series": np.arange(len(t), dtype=float).reshape(-1, 1)}
    written = cut([eye], [("S-1", ClockMap(offset, "markers", 5, 0.1), attempts)], tmp_path)
    assert [p.name for p in written] == ["xdf_Eye_tracker.csv", "xdf_streams.csv"]
    with open(tmp_path / "xdf_Eye_tracker.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    first = [r for r in rows if r["task_index"] == "0"]
    second = [r for r in rows if r["task_index"] == "1"]
    assert len(first) == 101 and len(second) == 51  # both ends inside
    assert float(first[0]["t_from_go_s"]) == pytest.approx(0.0, abs=1e-6)
    assert float(first[-1]["t_from_go_s"]) == pytest.approx(1.0, abs=1e-6)
    assert first[0]["pupil_mm"] == "200" and second[0]["status"] == "aborted"
    with open(tmp_path / "xdf_streams.csv", newline="") as f:
        [summary] = list(csv.DictReader(f))
    assert summary["samples"] == "600" and summary["samples_in_trials"] == "152" and summary["method"] == "markers"
