"""What leaves the operator PC about people: free text typed at the console, and the machine's name.

Free text is what the operator types: a note, the reason given with `abort_task` or `pause` (any
string argument named `text` or `reason` of an operator action). The session engine also quotes it
in records of its own (an attempt's abort reason `operator_abort: TEXT`, the `paused` event's reason,
a refusal "the session is paused (paused by the operator: TEXT)"). The study file's
`privacy.free_text` says what exports and recordings get of it:

* `redact` (the default): every copy that leaves the operator PC — the tables of `comanip export`
  and the session folder's `tables/`, `session.mcap`, `session.rrd` (built from the same messages)
  — gets `[redacted]` in its place, wherever it is quoted.
* `keep`: verbatim everywhere.

study.db always keeps the text verbatim: it is the operator's working record on one access-controlled
PC (what happened in a session, needed to resume and to report an incident), never shared as a file,
and `comanip participant withdraw` erases it with the rest of the person's rows. Why not redact it
there too: a note the operator cannot read back later would only move the note to paper, out of reach
of the withdrawal. docs/security.md states the rule for reviewers.

Redaction knows the texts (`Redactor.learn` from the operator's actions; `operator_texts` from the
database for a resumed session or an export) and replaces each wherever it appears in a string, but
not inside a longer word; when in doubt it removes more, never less.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from experiment_server.db import StudyDb

__all__ = ["DEFAULT_FREE_TEXT", "FREE_TEXT_ARGS", "REDACTED", "Redactor", "notice", "operator_texts", "session_redactors",
           "stored_policy"]

DEFAULT_FREE_TEXT = "redact"
REDACTED = "[redacted]"
FREE_TEXT_ARGS = ("text", "reason")
"""Operator action arguments that are typed by a person (note text, abort/pause reasons)."""


def _free_texts(args: Mapping[str, Any]) -> list[str]:
    return [v.strip() for k, v in args.items() if k in FREE_TEXT_ARGS and isinstance(v, str) and v.strip()]


class Redactor:
    """Replaces known free text in what goes to exports and recordings (no-op under `keep`)."""

    def __init__(self, policy: str = DEFAULT_FREE_TEXT, texts: Iterable[str] = ()) -> None:
        if policy not in ("keep", "redact"):
            raise ValueError(f"free_text must be keep or redact, got {policy!r}")
        self.policy = policy
        self._texts: set[str] = set()
        self._pattern: re.Pattern[str] | None = None
        for t in texts:
            self._add(t)

    @property
    def active(self) -> bool:
        return self.policy == "redact"

    def learn(self, args: Mapping[str, Any]) -> None:
        """Remember the free text of one operator action (call before its records are reported)."""
        for t in _free_texts(args):
            self._add(t)

    def _add(self, text: str) -> None:
        t = text.strip()
        if t and t not in self._texts:
            self._texts.add(t)
            # Longest first, so a text holding a shorter one goes whole; not inside a longer word.
            alternatives = "|".join(re.escape(x) for x in sorted(self._texts, key=len, reverse=True))
            self._pattern = re.compile(rf"(?<!\w)(?:{alternatives})(?!\w)")

    def text(self, value: str) -> str:
        if not self.active or self._pattern is None:
            return value
        return self._pattern.sub(REDACTED, value)

    def value(self, obj: Any) -> Any:
        """`obj` with every string in it (keys too) redacted; containers are copied, never changed."""
        if not self.active:
            return obj
        if isinstance(obj, str):
            return self.text(obj)
        if isinstance(obj, Mapping):
            return {self.text(k) if isinstance(k, str) else k: self.value(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return type(obj)(self.value(v) for v in obj)
        return obj

    def args(self, args: Mapping[str, Any]) -> dict[str, Any]:
        """An operator action's arguments: the typed ones redacted whole, the rest where they quote one."""
        if not self.active:
            return dict(args)
        return {k: REDACTED if k in FREE_TEXT_ARGS and isinstance(v, str) and v.strip() else self.value(v)
                for k, v in args.items()}

    def json_text(self, text: str | None, *, action_args: bool = False) -> str | None:
        """A JSON column (events.detail, operator_actions.args) redacted as its values, then written
        again; `action_args`: an object of operator action arguments (its typed ones redacted whole)."""
        if not self.active or not text:
            return text
        try:
            obj = json.loads(text)
        except ValueError:
            return self.text(text)
        out = self.args(obj) if action_args and isinstance(obj, dict) else self.value(obj)
        return json.dumps(out, sort_keys=True, separators=(",", ":"))


def operator_texts(db: StudyDb, session_ids: Sequence[str]) -> list[str]:
    """Every free text the operator typed in these sessions, from study.db (refused actions too)."""
    if not session_ids:
        return []
    marks = ",".join("?" * len(session_ids))
    out: list[str] = []
    for row in db.query(f"SELECT args FROM operator_actions WHERE session_id IN ({marks})", list(session_ids)):
        try:
            args = json.loads(row["args"] or "{}")
        except ValueError:
            continue
        if isinstance(args, Mapping):
            out += _free_texts(args)
    return out


def stored_policy(study_text: str) -> str:
    """`privacy.free_text` of a study file's text as stored with a session (the default if absent)."""
    import yaml

    try:
        tree = yaml.safe_load(study_text)
    except yaml.YAMLError:
        return DEFAULT_FREE_TEXT
    privacy = tree.get("privacy") if isinstance(tree, Mapping) else None
    policy = privacy.get("free_text") if isinstance(privacy, Mapping) else None
    return policy if policy in ("keep", "redact") else DEFAULT_FREE_TEXT


def session_redactors(db: StudyDb, session_ids: Sequence[str]) -> dict[str, Redactor]:
    """One Redactor per session: its study's policy and the texts typed in it."""
    out: dict[str, Redactor] = {}
    for sid in session_ids:
        row = db.session(sid)
        policy = stored_policy(row.study_text) if row is not None else DEFAULT_FREE_TEXT
        out[sid] = Redactor(policy, operator_texts(db, [sid]))
    return out


def notice(policy: str, reason: str = "") -> str:
    """What the console says once per session about the notes it stores."""
    why = f" Study file: {reason}" if reason else ""
    if policy == "keep":
        return ("privacy: notes and abort/pause reasons you type are stored verbatim in study.db, the exported "
                "tables, session.mcap and session.rrd (study file privacy.free_text: keep); never type a name."
                + why)
    return ("privacy: notes and abort/pause reasons you type are stored verbatim in study.db on this PC (erased by "
            "`comanip participant withdraw`) and written as [redacted] in exports, tables/, session.mcap and "
            "session.rrd (study file privacy.free_text: redact); never type a name." + why)
