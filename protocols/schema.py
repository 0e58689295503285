"""The JSON Schemas in `protocols/schemas/` are the single source of every message.

This module loads them, bundles each message schema into a self-contained document
(the `common.json` definitions it uses copied into its own `$defs`, because MCAP
readers and Foxglove resolve only internal references), and compiles validators.
Everything else — the codec, the recorder's MCAP schemas, docs/protocol.md and the
test vectors the C# tests read — is derived from what this module returns.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any, Callable

import fastjsonschema

SCHEMA_DIR = "schemas"
_SHARED = ("common", "envelope")
_COMMON_REF = "common.json#/$defs/"


@dataclass(frozen=True, slots=True)
class MessageType:
    """One message type: its name, where it travels, and its bundled payload schema."""

    name: str
    description: str
    links: tuple[str, ...]
    direction: str
    foxglove_schema: str | None
    payload_schema: dict[str, Any]
    examples: tuple[dict[str, Any], ...]


def _read(name: str) -> dict[str, Any]:
    text = resources.files(__package__).joinpath(SCHEMA_DIR, f"{name}.json").read_text(encoding="utf-8")
    return json.loads(text)


def schema_names() -> list[str]:
    """Names of the message schemas (every file but the shared ones), sorted."""
    files = resources.files(__package__).joinpath(SCHEMA_DIR).iterdir()
    names = [f.name[: -len(".json")] for f in files if f.name.endswith(".json")]
    return sorted(n for n in names if n not in _SHARED)


def _bundle(node: Any, common_defs: dict[str, Any], used: dict[str, Any]) -> Any:
    """Rewrite `common.json#/$defs/X` refs to `#/$defs/X`, collecting X (transitively) in `used`."""
    if isinstance(node, dict):
        out = {}
        for key, value in node.items():
            if key == "$ref" and isinstance(value, str) and value.startswith(_COMMON_REF):
                name = value[len(_COMMON_REF):]
                out[key] = f"#/$defs/{name}"
                if name not in used:
                    used[name] = None  # reserve first: definitions may refer to each other
                    used[name] = _bundle(common_defs[name], common_defs, used)
            elif key == "$ref" and isinstance(value, str) and value.startswith("#/$defs/"):
                # internal refs inside common.json itself
                name = value[len("#/$defs/"):]
                out[key] = value
                if name not in used:
                    used[name] = None
                    used[name] = _bundle(common_defs[name], common_defs, used)
            else:
                out[key] = _bundle(value, common_defs, used)
        return out
    if isinstance(node, list):
        return [_bundle(v, common_defs, used) for v in node]
    return node


@cache
def message_types() -> dict[str, MessageType]:
    """Every message type by name, with self-contained payload schemas."""
    common_defs = _read("common")["$defs"]
    types: dict[str, MessageType] = {}
    for name in schema_names():
        raw = _read(name)
        if raw.get("title") != name:
            raise ValueError(f"protocols/schemas/{name}.json: title must be {name!r}")
        used: dict[str, Any] = {}
        body = {k: v for k, v in raw.items() if not k.startswith("x-") and k != "examples"}
        bundled = _bundle(body, common_defs, used)
        bundled = {"$schema": "http://json-schema.org/draft-07/schema#", **bundled}
        if used:
            bundled["$defs"] = used
        types[name] = MessageType(
            name=name,
            description=raw.get("description", ""),
            links=tuple(raw.get("x-links", ())),
            direction=raw.get("x-direction", ""),
            foxglove_schema=raw.get("x-foxglove-schema"),
            payload_schema=bundled,
            examples=tuple(raw.get("examples", ())),
        )
    return types


def envelope_schema(type_name: str) -> dict[str, Any]:
    """The whole-message schema of one type: the envelope with its payload schema inlined."""
    mt = message_types()[type_name]
    env = _read("envelope")
    payload = copy.deepcopy(mt.payload_schema)
    defs = payload.pop("$defs", None)
    payload.pop("$schema", None)
    props = dict(env["properties"])
    props["type"] = {"const": type_name, "description": props["type"]["description"]}
    props["payload"] = payload
    out: dict[str, Any] = {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": type_name,
        "description": mt.description,
        "type": "object",
        "properties": props,
        "required": env["required"],
        "additionalProperties": False,
    }
    if defs:
        out["$defs"] = defs
    return out


@cache
def payload_validator(type_name: str) -> Callable[[Any], Any]:
    """Compiled validator of one payload schema (fastjsonschema: generated Python, cheap per call)."""
    return fastjsonschema.compile(message_types()[type_name].payload_schema)


@cache
def envelope_validator() -> Callable[[Any], Any]:
    env = {k: v for k, v in _read("envelope").items() if not k.startswith("$")}
    return fastjsonschema.compile({"$schema": "http://json-schema.org/draft-07/schema#", **env})
