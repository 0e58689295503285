"""Numbers and strings of the headset link that both ends must agree on.

They live in `protocols/` (not in the server) because the Unity client implements the same
rules, docs/protocol.md quotes them, and the server's configuration takes its defaults here.
"""

from __future__ import annotations

NOT_WELCOMED = "not_welcomed: send hello first"
"""`ack.reason` refusing a request from a connection that has not been welcomed: say hello again."""

ALIGNMENT_NEEDED = "alignment_needed: the session has no frame alignment; touch the CMO's corners and send them"
"""`alignment_result.reason` (with `ok: false`) of a result that answers no `alignment_points`: the
server asks for the frames' alignment. Sent to each headset that (re)joins while the session has
no accepted alignment; the headset collects the pairs and sends `alignment_points`."""

HELLO_RETRY_MS = 1000
"""A client repeats `hello` this often until `welcome` arrives."""

HEARTBEAT_INTERVAL_MS = 250
"""Default `welcome.heartbeat_interval_ms`: how often a client sends `heartbeat`."""

HEARTBEAT_TIMEOUT_MS = 1000
"""Default silence after which the server drops a welcomed client (the app hung)."""

SERVER_SILENT_MS = 1000
"""A client that hears nothing on its DEALER for max(4 x heartbeat interval, this) treats the
server as away and says hello again (every HELLO_RETRY_MS) until welcomed."""

CLOCK_SYNC_BURST = 8
CLOCK_SYNC_INTERVAL_S = 30.0
CLOCK_PING_TIMEOUT_MS = 500
