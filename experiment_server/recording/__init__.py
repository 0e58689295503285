"""The session recorder: every message on every link into one MCAP file and one rerun recording.

The MCAP file is the source of truth; the .rrd is a view of it, built by the same
code live (`SessionRecorder`) and after the fact (`replay.mcap_to_rrd`), so both
have the same entities.
"""

from experiment_server.recording.recorder import SessionRecorder as SessionRecorder
from experiment_server.recording.topics import topic_for as topic_for
