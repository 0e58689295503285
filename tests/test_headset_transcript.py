"""`comanip demo --headset external` with an outside headset, and the transcript in docs/protocol.md.

One real 1-set session: the demo starts the simulated gateway and the server, prints the headset
link's two addresses and waits; `comanip headset-sim`, started as a separate program from those two
lines alone (as an app developer's build would be), joins once the session waits at its first
survey, answers everything and leaves; the demo exits 0. The session's recording then gives the
headset-link transcript, whose steps must be those of the transcript committed in
protocols/protocol.template.md (and so docs/protocol.md): when the protocol or the procedure
changes, this fails until the transcript is regenerated (`python -m unity_bridge.transcript
SESSION --update`, then `python -m protocols.docs`).
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zmq

from protocols.codec import Inbox, check_payload
from unity_bridge.transcript import TEMPLATE, parse_block, read_session, skeleton

ROOT = Path(__file__).resolve().parents[1]
SPEED = float(os.environ.get("COMANIP_TEST_SPEED", "2"))
WAIT_S = 600.0  # generous: a shared machine; nothing here is a timing assertion
_ADDRESS = re.compile(r"^headset (stream|requests): tcp://127\.0\.0\.1:(\d+)$")
pytestmark = pytest.mark.timeout(2 * WAIT_S + 120)  # the module's one session runs in the first test's setup


def _lines(proc: subprocess.Popen[str], sink: list[str], q: queue.Queue[str]) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        sink.append(line)
        q.put(line)


def _wait_for_state(port: int, state: str) -> None:
    """Like a headset that comes late: subscribe and wait until the session is at `state`."""
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"session_state")
    sub.connect(f"tcp://127.0.0.1:{port}")
    inbox = Inbox("test.watch")
    end = time.monotonic() + WAIT_S
    try:
        while time.monotonic() < end:
            if sub.poll(200):
                msg = inbox.accept(sub.recv_multipart()[-1], "server")
                if msg is not None and msg.payload["state"] == state:
                    return
        raise AssertionError(f"the session never reached {state}")
    finally:
        sub.close(0)


@pytest.fixture(scope="module")
def external_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("external") / "demo"
    env = {**os.environ, "TELEMETRY_ENABLED": "false", "PYTHONUNBUFFERED": "1"}
    demo_err = out.parent / "demo.stderr"
    err_file = demo_err.open("w", encoding="utf-8")
    sim_log = out.parent / "headset-sim.log"
    sim_out = sim_log.open("w", encoding="utf-8")
    # Its own process group: if the test gives up, the demo's gateway and server go with it.
    demo = subprocess.Popen([sys.executable, "-m", "comanip", "demo", "--headset", "external", "--sets", "1",
                             "--speed", f"{SPEED:g}", "--out", str(out)], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=err_file, start_new_session=True)
    printed: list[str] = []
    q: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=_lines, args=(demo, printed, q), daemon=True)
    reader.start()
    sim = None
    try:
        ports: dict[str, int] = {}
        end = time.monotonic() + WAIT_S
        while len(ports) < 2 and time.monotonic() < end and demo.poll() is None:
            try:
                m = _ADDRESS.match(q.get(timeout=1).rstrip("\n"))
            except queue.Empty:
                continue
            if m:
                ports[m[1]] = int(m[2])
        assert len(ports) == 2, f"the demo did not print both addresses: {printed}"
        _wait_for_state(ports["stream"], "pre_survey")
        # Its console to a file: a pipe nobody reads until the end fills, and a simulator blocked
        # on print stops sending heartbeats.
        sim = subprocess.Popen([sys.executable, "-m", "comanip", "headset-sim", "--connect",
                                f"127.0.0.1:{ports['stream']}", "--request-port", str(ports["requests"]),
                                "--until-ended", "--speed", f"{SPEED:g}"], cwd=ROOT, env=env, text=True,
                               stdout=sim_out, stderr=subprocess.STDOUT)
        demo.wait(timeout=WAIT_S)
        reader.join(timeout=10)
        sim.wait(timeout=60)
        sim_out.flush()
        return {"code": demo.returncode, "printed": printed, "err": demo_err.read_text(), "sim_code": sim.returncode,
                "sim_err": sim_log.read_text()}
    finally:
        if sim is not None and sim.poll() is None:
            sim.kill()
            sim.wait()
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGINT)  # the demo stops its gateway and server on Ctrl-C
            try:
                demo.wait(timeout=60)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(demo.pid, signal.SIGKILL)  # whatever of the group is left
        except ProcessLookupError:
            pass
        demo.wait()
        err_file.close()
        sim_out.close()


def _session_folder(printed: list[str]) -> Path:
    line = next(ln for ln in printed if "session folder :" in ln)
    return Path(line.split("session folder :", 1)[1].strip())


def test_demo_waits_for_an_outside_headset_and_exits_0_at_the_end(external_run: dict) -> None:
    assert external_run["code"] == 0, external_run["err"][-3000:]
    assert external_run["sim_code"] == 0, external_run["sim_err"][-3000:]
    text = "".join(external_run["printed"])
    assert sum(bool(_ADDRESS.match(ln.rstrip("\n"))) for ln in external_run["printed"]) == 2
    assert "waiting for a headset to say hello" in text
    assert "headset-sim said hello" in text
    assert text.index("headset-sim said hello") < text.index("ended set 1/1")
    lines = read_session(_session_folder(external_run["printed"]))
    answered = [ln.type for ln in lines if ln.arrow == "H->S" and ln.type in ("survey_answer", "tlx_answer")]
    assert answered == ["survey_answer", "tlx_answer", "survey_answer"]  # pre, the set's TLX, post


def test_the_transcript_in_the_protocol_docs_has_the_steps_of_a_fresh_run(external_run: dict) -> None:
    assert external_run["code"] == 0, external_run["err"][-3000:]
    fresh = read_session(_session_folder(external_run["printed"]))
    committed = parse_block(TEMPLATE.read_text(encoding="utf-8"))
    for link in ("requests", "stream"):
        assert skeleton(committed, link) == skeleton(fresh, link), (
            f"the {link} steps of docs/protocol.md's transcript are stale: regenerate it "
            "(python -m unity_bridge.transcript SESSION --update; python -m protocols.docs)")
    for ln in committed:  # every message shown is still valid as printed
        check_payload(ln.type, ln.payload)
    assert {ln.type for ln in fresh} <= {ln.type for ln in committed}  # every kind of message is shown once
    generated = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert [ln.payload for ln in parse_block(generated)] == [ln.payload for ln in committed]


def test_the_client_section_names_every_stream_topic_and_request_type() -> None:
    """docs/protocol.md lists the topics to subscribe to and the requests and their answers by name."""
    from unity_bridge.server import request_types, stream_types

    text = TEMPLATE.read_text(encoding="utf-8")
    step = text[text.index("2. The headset connects its SUB"):text.index("3. The headset sends `hello`")]
    assert set(re.findall(r"`(\w+)`", step)) >= stream_types()
    answered = text[text.index("Every request is answered"):text.index("**What is pending")]
    assert set(re.findall(r"`(\w+)`", answered)) >= request_types()
