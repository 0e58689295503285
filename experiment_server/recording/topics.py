"""MCAP topic names: one rule, used by the recorder, replay and analysis.

- `/<type>` for what the server publishes on its headset stream (its own view of the
  session: /cmo_pose, /task_goal, /session_state, /ui_prompt, /clock_offset, ...);
- `/headset/<client>/in/<type>` and `/headset/<client>/out/<type>` for a headset's
  requests and the replies to it;
- `/gateway/in/<type>` (state stream, acks) and `/gateway/out/<type>` (commands,
  deadman heartbeats);
- `/session/<type>` for session events and operator actions;
- `/foxglove/...` for the same poses again under Foxglove's well-known schemas, and the 3D
  scene (`/foxglove/scene`, foxglove.SceneUpdate: region, nodes, CMO, base, goal).
"""

from __future__ import annotations

from typing import Literal

Link = Literal["stream", "headset", "gateway", "session"]
Direction = Literal["in", "out"]


def topic_for(link: Link, type_name: str, direction: Direction = "out", peer: str | None = None) -> str:
    if link == "stream":
        return f"/{type_name}"
    if link == "headset":
        return f"/headset/{peer or 'unknown'}/{direction}/{type_name}"
    if link == "gateway":
        return f"/gateway/{direction}/{type_name}"
    if link == "session":
        return f"/session/{type_name}"
    raise ValueError(f"unknown link {link!r}")


FOXGLOVE_CMO = "/foxglove/cmo_pose"
FOXGLOVE_GOAL = "/foxglove/goal_pose"
FOXGLOVE_BASE = "/foxglove/base_pose"
FOXGLOVE_TF = "/foxglove/tf"
FOXGLOVE_SCENE = "/foxglove/scene"
