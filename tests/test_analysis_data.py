"""Session loaders: the folder contract, bad rows, damaged MCAP files, the reference table."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from analysis import data
from analysis.synthetic import SyntheticStudy, write_study
from protocols.schema import envelope_validator, payload_validator

SMALL = SyntheticStudy(participants=2, sets=2, analysis_sets=1, rate_hz=60.0, seed=3)


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> list[Path]:
    return write_study(tmp_path_factory.mktemp("study"), SMALL)


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def rewrite(path: Path, table: list[dict[str, str]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)


def copy_session(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_synthetic_session_follows_the_contract(study):
    folder = study[0]
    for rel in (data.TRIALS_CSV, data.TLX_CSV, data.SURVEY_CSV, data.PLAN_JSON, data.MANIFEST_JSON, data.SESSION_MCAP):
        assert (folder / rel).is_file(), rel
    assert list(rows(folder / data.TRIALS_CSV)[0]) == list(data.TRIAL_COLUMNS)
    assert list(rows(folder / data.TLX_CSV)[0]) == list(data.TLX_COLUMNS)
    assert list(rows(folder / data.SURVEY_CSV)[0]) == list(data.SURVEY_COLUMNS)
    with (folder / data.SESSION_MCAP).open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert data.CMO_POSE_TOPIC in topics
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        checked = 0
        for _, channel, message in reader.iter_messages(topics=[data.CMO_POSE_TOPIC]):
            env = json.loads(message.data)
            envelope_validator()(env)
            payload_validator("cmo_pose")(env["payload"])
            assert env["stamp_ns"] == message.log_time
            checked += 1
            if checked == 200:
                break
    assert checked == 200


def test_load_session_attaches_trajectories(study):
    s = data.load_session(study[0])
    assert s.problems == ()
    assert s.usable and len(s.participant_ids) == 1
    done = [t for t in s.trials if t.status == "completed"]
    assert len(done) >= 2 * 8
    for t in done:
        traj = t.trajectory
        assert traj is not None and len(traj) > 0
        assert traj.t_ns[0] <= t.go_ns and traj.t_ns[-1] >= t.completed_ns
        assert not traj.t_ns.flags.writeable
    assert len(s.tlx) == 2 and all(r.weighted and r.weights for r in s.tlx)
    assert {a.questionnaire for a in s.survey} == {"pre", "post"}


def test_poses_only_for_the_trials_asked_for(study):
    s = data.load_session(study[0], wants_poses=lambda t: t.counts_for_analysis)
    done = [t for t in s.trials if t.status == "completed"]
    assert {t.counts_for_analysis for t in done} == {True, False}
    assert all((t.trajectory is not None) == t.counts_for_analysis for t in done)
    assert s.pose_count < data.load_session(study[0]).pose_count


def test_trajectory_between_is_inclusive():
    traj = data.Trajectory(np.array([0, 10, 20, 30]), np.zeros(4), np.zeros(4), np.zeros(4))
    assert list(traj.between(10, 20).t_ns) == [10, 20]
    assert len(traj.between(31, 40)) == 0


def test_bad_rows_are_skipped_with_file_line_and_field(tmp_path, study):
    folder = copy_session(study[0], tmp_path / "s")
    trials = rows(folder / data.TRIALS_CSV)
    trials[0]["go_ns"] = "soon"
    trials[1]["status"] = "lost"
    trials[2]["completed_ns"] = trials[2]["go_ns"]
    rewrite(folder / data.TRIALS_CSV, trials)
    tlx_rows = rows(folder / data.TLX_CSV)
    tlx_rows[0]["temporal"] = "33"
    tlx_rows[1]["raw_score"] = "99"
    rewrite(folder / data.TLX_CSV, tlx_rows)
    survey = rows(folder / data.SURVEY_CSV)
    survey[0]["value"] = "9"
    rewrite(folder / data.SURVEY_CSV, survey)

    s = data.load_session(folder)
    text = "\n".join(s.problems)
    assert "tables/trials.csv line 2 field go_ns: 'soon' is not an integer, row skipped" in text
    assert "tables/trials.csv line 3 field status: 'lost' is not one of ['completed', 'aborted']" in text
    assert "tables/trials.csv line 4 field completed_ns" in text
    assert "tables/tlx.csv line 2: rating 'temporal' = 33 is not a multiple of 5, row skipped" in text
    assert "stored raw_score 99.0 differs" in text
    assert "tables/survey_answers.csv line 2 field value: 9 is outside 1..7" in text
    assert len(s.trials) == len(trials) - 3 and len(s.tlx) == 1 and len(s.survey) == len(survey) - 1


def test_missing_pieces_are_named(tmp_path, study):
    folder = copy_session(study[0], tmp_path / "s")
    (folder / data.TLX_CSV).unlink()
    (folder / data.SESSION_MCAP).unlink()
    (folder / data.PLAN_JSON).write_text("{not json")
    trials = rows(folder / data.TRIALS_CSV)
    for r in trials:
        del r["goal_yaw"]
    rewrite(folder / data.TRIALS_CSV, trials)
    s = data.load_session(folder)
    text = "\n".join(s.problems)
    assert "tables/tlx.csv: missing, skipped" in text
    assert "tables/trials.csv: missing column(s) ['goal_yaw'], table skipped" in text
    assert "plan.json: unreadable" in text
    assert s.trials == () and s.tlx == () and s.survey and s.usable


def test_truncated_mcap_keeps_what_was_written(tmp_path, study):
    folder = copy_session(study[0], tmp_path / "s")
    full = data.read_cmo_poses(folder / data.SESSION_MCAP)
    path = folder / data.SESSION_MCAP
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    problems: list[str] = []
    part = data.read_cmo_poses(path, problems=problems)
    assert 0 < len(part) < len(full)
    np.testing.assert_array_equal(part.t_ns, full.t_ns[: len(part)])
    assert len(problems) == 1 and "truncated or corrupt" in problems[0] and f"kept the {len(part)}" in problems[0]
    s = data.load_session(folder)
    covered = [t for t in s.trials if t.status == "completed" and len(t.trajectory)]
    assert 0 < len(covered) < sum(t.status == "completed" for t in s.trials)


def test_corrupted_chunk_is_caught(tmp_path, study):
    folder = copy_session(study[0], tmp_path / "s")
    path = folder / data.SESSION_MCAP
    raw = bytearray(path.read_bytes())
    mid = len(raw) // 2
    raw[mid : mid + 64] = bytes(64)
    path.write_bytes(bytes(raw))
    problems: list[str] = []
    part = data.read_cmo_poses(path, problems=problems)
    assert len(part) > 0
    assert any("truncated or corrupt" in p for p in problems)


def test_pose_windows_and_bad_messages(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "poses.mcap"
    w = Writer(str(path))
    w.start()
    sid = w.register_schema("cmo_pose", "jsonschema", b"{}")
    ch = w.register_channel(data.CMO_POSE_TOPIC, "json", sid)
    other = w.register_channel("/elsewhere", "json", sid)

    def pose(t, x, frame="world"):
        payload = {"timestamp": {"sec": 0, "nsec": t * 100}, "frame_id": frame,
                   "pose": {"position": {"x": x, "y": 0.0, "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}  # fmt: skip
        return json.dumps({"type": "cmo_pose", "version": 1, "seq": t, "stamp_ns": t, "payload": payload}).encode()

    for t in range(10):
        w.add_message(ch, log_time=t * 100, data=pose(t, float(t)), publish_time=t * 100)
    w.add_message(ch, log_time=250, data=pose(99, 9.0, frame="base"), publish_time=250)
    w.add_message(ch, log_time=260, data=b"{broken", publish_time=260)
    w.add_message(ch, log_time=300, data=pose(3, 3.5), publish_time=300)  # repeated log time
    w.add_message(other, log_time=150, data=pose(1, 50.0), publish_time=150)
    w.finish()
    problems: list[str] = []
    traj = data.read_cmo_poses(path, windows=[(100, 300), (800, 850)], problems=problems)
    assert list(traj.t_ns) == [100, 200, 300, 800]
    assert list(traj.x) == [1.0, 2.0, 3.0, 8.0]
    text = "\n".join(problems)
    assert "1 /cmo_pose message(s) skipped: frame_id 'base' is not 'world'" in text
    assert "1 /cmo_pose message(s) skipped: undecodable JSON payload" in text
    assert "1 /cmo_pose sample(s) with a repeated time dropped" in text


def test_sample_times_undo_bursty_logging():
    rng = np.random.default_rng(1)
    sampled = 5_000_000_000 + np.arange(3000) * 8_333_333  # a 120 Hz sender clock, 25 s
    offset = 123_456_789_000  # sender clock -> log clock
    # the recorder logs in bursts: each pose waits for the next 20 ms tick, plus up to 3 ms more
    delay = (-sampled) % 20_000_000 + rng.integers(0, 3_000_000, len(sampled))
    delay[::50] = 0  # now and then a pose is logged at once (the minimum-delay samples)
    log = sampled + offset + delay
    t = data.sample_times(log, sampled)
    np.testing.assert_array_equal(t, sampled + offset)
    # a slow drift of the sender's clock (50 ppm) is followed to within a fraction of a sample
    drifted = sampled + ((sampled - sampled[0]) * 50e-6).astype(np.int64)
    t = data.sample_times(sampled + offset + delay, drifted)
    assert np.max(np.abs(t - (sampled + offset))) < 1_000_000
    assert len(data.sample_times(np.array([], dtype=np.int64), np.array([], dtype=np.int64))) == 0


def test_poses_without_timestamps_fall_back_to_log_time():
    problems: list[str] = []
    traj = data._to_trajectory([30, 10, 20], [0, 0, 0], [3.0, 1.0, 2.0], [0.0] * 3, [0.0] * 3, "f.mcap", problems)
    assert list(traj.t_ns) == [10, 20, 30] and list(traj.x) == [1.0, 2.0, 3.0]
    assert "pose timestamps do not advance; timing poses by MCAP log time" in problems[0]


def library_poses(path: Path) -> list[tuple[int, float]]:
    """(log time, x) of every /cmo_pose message as mcap's own StreamReader salvages them."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    ids, out = set(), []
    try:
        for r in StreamReader(str(path), validate_crcs=True).records:
            if isinstance(r, Channel) and r.topic == data.CMO_POSE_TOPIC:
                ids.add(r.id)
            elif isinstance(r, Message) and r.channel_id in ids:
                out.append((r.log_time, json.loads(r.data)["payload"]["pose"]["position"]["x"]))
    except McapError:
        pass
    return sorted(out)


@pytest.mark.parametrize("compression, chunked", [("zstd", True), ("lz4", True), ("none", True), ("none", False)])
def test_pose_reader_agrees_with_the_mcap_library(tmp_path, compression, chunked):
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "poses.mcap"
    w = Writer(str(path), chunk_size=4096, compression=CompressionType[compression.upper()], use_chunking=chunked)
    w.start()
    sid = w.register_schema("comanip.cmo_pose", "jsonschema", b"{}")
    other = w.register_channel("/gateway/in/gateway_state", "json", sid)
    ch = w.register_channel(data.CMO_POSE_TOPIC, "json", sid)
    rng = np.random.default_rng(5)
    for i in range(3000):
        x = float(rng.normal())
        payload = {"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "world",
                   "pose": {"position": {"x": x, "y": 0.5, "z": 0.9}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}  # fmt: skip
        blob = json.dumps({"type": "cmo_pose", "version": 1, "seq": i, "stamp_ns": i, "payload": payload}).encode()
        w.add_message(ch if i % 3 else other, log_time=1000 + 10 * i, data=blob, publish_time=0)
    w.finish()
    expected = library_poses(path)
    got = data.read_cmo_poses(path)
    assert list(zip(got.t_ns.tolist(), got.x.tolist(), strict=True)) == expected and len(expected) == 2000
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) * 2 // 3])
    problems: list[str] = []
    cut = data.read_cmo_poses(path, problems=problems)
    expected = library_poses(path)
    assert list(zip(cut.t_ns.tolist(), cut.x.tolist(), strict=True)) == expected
    assert 0 < len(expected) < 2000 and "truncated or corrupt" in problems[0]


def test_find_sessions(tmp_path, study):
    root = tmp_path / "data"
    copy_session(study[0], root / "site" / "a")
    copy_session(study[1], root / "b")
    (root / "empty").mkdir()
    found, notes = data.find_sessions([root, tmp_path / "nope", root / "b"])
    assert [p.name for p in found] == ["b", "a"]
    assert notes == [f"{tmp_path / 'nope'}: does not exist, skipped"]
    _, notes = data.find_sessions([root / "empty"])
    assert "no session folder found" in notes[0]


def test_reference_table(tmp_path):
    ref = tmp_path / "hh.csv"
    ref.write_text("task,completion_time_s,scaled_path_length\nt_x+,4.1,1.1\nt_x+,5.0,\nt_y-,6.2,1.3\n")
    out = data.load_reference(ref)
    assert out == {"completion_time_s": {"t_x+": [4.1, 5.0], "t_y-": [6.2]},
                   "scaled_path_length": {"t_x+": [1.1], "t_y-": [1.3]}}  # fmt: skip
    ref.write_text("task,completion_time_s\nt_x+,fast\n")
    with pytest.raises(data.DataError, match=r"hh.csv line 2 field completion_time_s: 'fast' is not a number"):
        data.load_reference(ref)
    ref.write_text("trial,time\n1,2\n")
    with pytest.raises(data.DataError, match="needs a 'task' column"):
        data.load_reference(ref)
    with pytest.raises(data.DataError, match="cannot read"):
        data.load_reference(tmp_path / "missing.csv")
