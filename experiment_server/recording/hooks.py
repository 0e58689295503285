"""The runner's `Recorder` hooks backed by `SessionRecorder`: what lands in a session folder.

A session folder gets `session.mcap`, `session.rrd` and `manifest.json` beside the server's
`plan.json` and tables. A resumed session cannot append to an MCAP file, so the crashed run's
file is first salvaged into `parts/` and a new `session.mcap` is started; when the session is
closed, the parts and the new file are merged (in log-time order) back into one `session.mcap`
and the .rrd is rebuilt from it, so a session is always one MCAP file and one recording.
"""

from __future__ import annotations

import logging
import os
import socket
from pathlib import Path

from experiment_server.recording.manifest import build_manifest, write_manifest
from experiment_server.recording.recorder import MCAP_NAME, RRD_NAME, SessionRecorder
from experiment_server.recording.recover import recover
from experiment_server.runner import NullRecorder
from experiment_server.sessions import OpenSession
from protocols.codec import Message

log = logging.getLogger("comanip.recorder")

PARTS = "parts"


class FolderRecorder(NullRecorder):
    """Records one session into its folder from the moment it is made (before the links open, so
    no early message is missed); `study_path`, `hosts` and `manifest_extra` go into the manifest."""

    def __init__(self, session: OpenSession, *, study_path: Path, hosts: dict[str, str] | None = None,
                 live: bool = False, rerun_rate_hz: float = 50.0,
                 manifest_extra: dict[str, object] | None = None) -> None:
        self.session = session
        self.study_path = Path(study_path)
        self.hosts = hosts or {"experiment_server": socket.gethostname()}
        self.rerun_rate_hz = rerun_rate_hz
        self.manifest_extra = dict(manifest_extra or {})
        self.clock_offsets: dict[str, dict[str, int]] = {}
        self._status: str | None = None
        folder = session.folder
        if (folder / MCAP_NAME).exists():
            self._salvage_previous_run(folder)
        self._had_parts = (folder / PARTS).is_dir() and any((folder / PARTS).glob("session.part*[0-9].mcap"))
        self.recorder: SessionRecorder | None = SessionRecorder(
            folder, session_id=session.session_id, live=live, rerun_rate_hz=rerun_rate_hz)
        self._resumed = self._had_parts
        self._write_manifest()
        plan = folder / "plan.json"
        if plan.exists():
            self.recorder.attach("plan.json", "application/json", plan.read_bytes())
        self.recorder.attach(self.study_path.name, "application/yaml", self.study_path.read_bytes())

    # --- hooks ---------------------------------------------------------------------------------

    def on_session_open(self, session: OpenSession, resumed: bool) -> None:
        self._resumed = resumed
        self._write_manifest()

    def on_message(self, link: str, direction: str, message: Message, peer: str | None) -> None:
        if self.recorder is not None:
            self.recorder.record(link, message, direction=direction, peer=peer)  # type: ignore[arg-type]

    def on_clock_offset(self, peer: str, offset_ns: int) -> None:
        if self.recorder is not None:
            self.recorder.set_peer_offset(peer, offset_ns)
        self.clock_offsets[peer] = {"offset_ns": int(offset_ns)}

    def on_session_end(self, status: str) -> None:
        self._status = status
        self._write_manifest()

    def close(self) -> None:
        if self.recorder is None:
            return
        self.recorder.close()
        self.recorder = None
        if self._had_parts:
            self._merge_parts(self.session.folder)
        self._write_manifest()

    # --- files ---------------------------------------------------------------------------------

    def _salvage_previous_run(self, folder: Path) -> None:
        parts = folder / PARTS
        parts.mkdir(exist_ok=True)
        n = len(list(parts.glob("session.part*[0-9].mcap"))) + 1
        report = recover(folder / MCAP_NAME, parts / f"session.part{n}.mcap")
        log.warning("resumed session: kept %d messages of the previous run in %s/session.part%d.mcap (%s)",
                    report.messages, PARTS, n, report.stopped_at)
        os.replace(folder / MCAP_NAME, parts / f"session.part{n}.killed.mcap")
        if (folder / RRD_NAME).exists():
            os.replace(folder / RRD_NAME, parts / f"session.part{n}.rrd")

    def _merge_parts(self, folder: Path) -> None:
        from experiment_server.recording.merge import merge_mcaps
        from experiment_server.recording.replay import mcap_to_rrd

        parts = (folder / PARTS).glob("session.part*[0-9].mcap")
        sources = sorted(parts, key=lambda p: int(p.stem.removeprefix("session.part"))) + [folder / MCAP_NAME]
        merged = folder / "session.merged.mcap"
        merge_mcaps(sources, merged)
        os.replace(folder / MCAP_NAME, folder / PARTS / "session.last.mcap")
        os.replace(merged, folder / MCAP_NAME)
        mcap_to_rrd(folder / MCAP_NAME, folder / RRD_NAME, rate_hz=self.rerun_rate_hz)

    def _write_manifest(self) -> None:
        s = self.session
        seeds = {"study_seed": s.study.seed, "plan_seed": getattr(s.row, "plan_seed", None)}
        extra: dict[str, object] = {"files": {"mcap": MCAP_NAME, "rrd": RRD_NAME, "plan": "plan.json"},
                                    "resumed": self._resumed, "status": self._status, **self.manifest_extra}
        manifest = build_manifest(session_id=s.session_id, participant_id=s.participant_id,
                                  study_path=self.study_path, seeds=seeds, hosts=self.hosts,
                                  clock_offsets=self.clock_offsets, extra=extra)
        write_manifest(s.folder, manifest)
