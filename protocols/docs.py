"""Write docs/protocol.md from protocols/protocol.template.md and the schemas.

The prose lives in the template; every table (links, envelope, message index, fields of
each message, shared types) and every number (ports, limits, heartbeat and clock-sync
defaults) is filled in from the code, so the document cannot drift from the protocol.
`python -m protocols.docs` rewrites the file; `--check` exits 1 if it is stale (a test
does the same).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

from protocols import headset_rules as rules
from protocols.codec import MAX_MESSAGE_BYTES, PROTOCOL_VERSION, SUPPORTED_VERSIONS
from protocols.links import LINKS
from protocols.schema import message_types
from protocols.transport import STREAM_OPTIONS, TRANSPORT_MAX_BYTES

HERE = Path(__file__).resolve().parent
TEMPLATE = HERE / "protocol.template.md"
OUTPUT = HERE.parent / "docs" / "protocol.md"
_PLACEHOLDER = re.compile(r"\{\{([a-z_]+)\}\}")
_CONSTRAINTS = (("minimum", ">= {}"), ("exclusiveMinimum", "> {}"), ("maximum", "<= {}"), ("multipleOf", "step {}"),
                ("minLength", "length >= {}"), ("maxLength", "length <= {}"), ("pattern", "pattern `{}`"),
                ("minItems", ">= {} items"), ("maxItems", "<= {} items"), ("maxProperties", "<= {} entries"))


def _read_schema(name: str) -> dict[str, Any]:
    return json.loads((HERE / "schemas" / f"{name}.json").read_text(encoding="utf-8"))


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _anchor(name: str) -> str:
    return name.lower().replace("_", "-").replace(".", "")


def _type(node: dict[str, Any]) -> str:
    """A short human rendering of one schema node's type."""
    if "$ref" in node:
        name = node["$ref"].rsplit("/", 1)[1]
        return f"[{name}](#{_anchor(name)})"
    if "oneOf" in node:
        return " or ".join(_type(n) for n in node["oneOf"])
    if "enum" in node:
        return "one of " + ", ".join(f"`{json.dumps(v)}`" for v in node["enum"])
    if "const" in node:
        return f"`{json.dumps(node['const'])}`"
    t = node.get("type", "any")
    types = t if isinstance(t, list) else [t]
    out = []
    for one in types:
        if one == "array" and "items" in node:
            out.append(f"array of {_type(node['items'])}")
        elif one == "object" and "additionalProperties" in node and isinstance(node["additionalProperties"], dict):
            out.append(f"map of string to {_type(node['additionalProperties'])}")
        else:
            out.append(one)
    return " or ".join(out)


def _constraints(node: dict[str, Any]) -> str:
    parts = [fmt.format(node[k]) for k, fmt in _CONSTRAINTS if k in node]
    items = node.get("items")
    if isinstance(items, dict):
        inner = [fmt.format(items[k]) for k, fmt in _CONSTRAINTS if k in items]
        if inner:
            parts.append("each " + ", ".join(inner))
    return ", ".join(parts)


def _field_rows(node: dict[str, Any], prefix: str = "") -> list[str]:
    rows = []
    required = set(node.get("required", ()))
    for name, prop in node.get("properties", {}).items():
        path = f"{prefix}{name}"
        rows.append(f"| `{path}` | {_cell(_type(prop))} | {'yes' if name in required else 'no'} | "
                    f"{_cell(_constraints(prop))} | {_cell(prop.get('description', ''))} |")
        if prop.get("type") == "object" and "properties" in prop:
            rows += _field_rows(prop, f"{path}.")
        items = prop.get("items")
        if isinstance(items, dict) and items.get("type") == "object" and "properties" in items:
            rows += _field_rows(items, f"{path}[].")
    return rows


def _fields_table(node: dict[str, Any]) -> str:
    rows = _field_rows(node)
    if not rows:
        return ""
    return "\n".join(["| field | type | required | limits | meaning |", "|---|---|---|---|---|", *rows])


def _pretty(value: Any, indent: int = 0) -> str:
    """JSON with every object or array that fits in 88 columns kept on one line."""
    flat = json.dumps(value, separators=(", ", ": "))
    if len(flat) + indent <= 88 or not isinstance(value, (dict, list)) or not value:
        return flat
    pad = " " * (indent + 2)
    if isinstance(value, dict):
        inner = [f"{pad}{json.dumps(k)}: {_pretty(v, indent + 2)}" for k, v in value.items()]
        return "{\n" + ",\n".join(inner) + "\n" + " " * indent + "}"
    inner = [f"{pad}{_pretty(v, indent + 2)}" for v in value]
    return "[\n" + ",\n".join(inner) + "\n" + " " * indent + "]"


def links_table() -> str:
    rows = ["| link | binds | connects | port | frames | carries |", "|---|---|---|---|---|---|"]
    for ln in LINKS:
        port = str(ln.default_port) if ln.default_port is not None else "-"
        binds = f"{ln.binder}: **{ln.bind_socket}**" if ln.bind_socket != "-" else "-"
        connects = f"{ln.connector}: **{ln.connect_socket}**" if ln.connect_socket != "-" else "-"
        framing = f"`{ln.framing}`" if ln.framing != "-" else "-"
        rows.append(f"| `{ln.name}` | {binds} | {connects} | {port} | {framing} | {_cell(ln.carries)} |")
    return "\n".join(rows)


def envelope_table() -> str:
    return _fields_table(_read_schema("envelope"))


def _ordered() -> list[str]:
    order = {ln.name: i for i, ln in enumerate(LINKS)}
    types = message_types()
    return sorted(types, key=lambda n: (min((order.get(x, 99) for x in types[n].links), default=99), n))


def message_index() -> str:
    rows = ["| message | links | direction | what it is |", "|---|---|---|---|"]
    types = message_types()
    for name in _ordered():
        mt = types[name]
        summary = mt.description.split(". ")[0].rstrip(".") + "."
        rows.append(f"| [`{name}`](#{_anchor(name)}) | {', '.join(f'`{x}`' for x in mt.links)} | "
                    f"{_cell(mt.direction)} | {_cell(summary)} |")
    return "\n".join(rows)


def message_reference() -> str:
    out = []
    types = message_types()
    for name in _ordered():
        mt = types[name]
        raw = _read_schema(name)
        out.append(f"### {name}\n")
        out.append(f"{mt.description}\n")
        meta = f"Links: {', '.join(f'`{x}`' for x in mt.links)}. Direction: {mt.direction}."
        if mt.foxglove_schema:
            meta += f" Field layout of `{mt.foxglove_schema}` (renders natively in Foxglove)."
        out.append(meta + "\n")
        if "$ref" in raw and "properties" not in raw:
            out.append(f"Payload: {_type(raw)}.\n")
        else:
            out.append(_fields_table(raw) + "\n")
        for ex in mt.examples:
            out.append("```json\n" + _pretty(ex) + "\n```\n")
    return "\n".join(out).rstrip() + "\n"


def common_types() -> str:
    out = []
    for name, node in _read_schema("common")["$defs"].items():
        out.append(f"### {name}\n")
        if node.get("description"):
            out.append(node["description"] + "\n")
        table = _fields_table(node)
        out.append((table if table else f"{_type(node)}" + (f", {_constraints(node)}" if _constraints(node) else ""))
                   + "\n")
    return "\n".join(out).rstrip() + "\n"


def facts() -> dict[str, str]:
    """The numbers the prose quotes, read from the code that sets them."""
    opt = STREAM_OPTIONS
    return {
        "protocol_version": str(PROTOCOL_VERSION),
        "supported_versions": ", ".join(map(str, SUPPORTED_VERSIONS)),
        "max_message_bytes": f"{MAX_MESSAGE_BYTES:,}",
        "transport_max_bytes": f"{TRANSPORT_MAX_BYTES:,}",
        "zmtp_ivl_ms": str(opt.heartbeat_ivl_ms),
        "zmtp_timeout_ms": str(opt.heartbeat_timeout_ms),
        "zmtp_ttl_ms": str(opt.heartbeat_ttl_ms),
        "stream_sndhwm": str(opt.sndhwm),
        "heartbeat_interval_ms": str(rules.HEARTBEAT_INTERVAL_MS),
        "heartbeat_timeout_ms": str(rules.HEARTBEAT_TIMEOUT_MS),
        "clock_sync_burst": str(rules.CLOCK_SYNC_BURST),
        "clock_sync_interval_s": f"{rules.CLOCK_SYNC_INTERVAL_S:g}",
        "clock_ping_timeout_ms": str(rules.CLOCK_PING_TIMEOUT_MS),
        "hello_retry_s": f"{rules.HELLO_RETRY_MS / 1000:g}",
        "server_silent_ms": str(rules.SERVER_SILENT_MS),
        "not_welcomed": rules.NOT_WELCOMED,
        "alignment_needed": rules.ALIGNMENT_NEEDED,
    }


def render() -> str:
    values = {"links_table": links_table(), "envelope_table": envelope_table(), "message_index": message_index(),
              "message_reference": message_reference(), "common_types": common_types(), **facts()}
    template = TEMPLATE.read_text(encoding="utf-8")
    missing = sorted(set(_PLACEHOLDER.findall(template)) - set(values))
    if missing:
        raise KeyError(f"{TEMPLATE}: unknown placeholder(s) {', '.join(missing)}")
    return _PLACEHOLDER.sub(lambda m: values[m.group(1)], template)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m protocols.docs", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/protocol.md is not up to date")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = OUTPUT.read_text(encoding="utf-8") if OUTPUT.exists() else ""
        if current != text:
            print(f"{OUTPUT} is stale: run `python -m protocols.docs`", file=sys.stderr)
            return 1
        return 0
    OUTPUT.parent.mkdir(exist_ok=True)
    OUTPUT.write_text(text, encoding="utf-8")
    print(f"wrote {OUTPUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
