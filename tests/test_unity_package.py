"""The Unity package stays in step with the schemas and stays a valid UPM package.

The C# behaviour itself is tested by the package's NUnit tests under mono
(`unity_bridge/unity/Tests/run-mono.sh`, run by `make test`); these checks need no mono.
"""

from __future__ import annotations

import json
import re

from unity_bridge import unity_codegen
from unity_bridge.unity_codegen import PACKAGE_DIR, render_messages, stale_files

PROTOCOL_DIR = PACKAGE_DIR / "Runtime" / "Protocol"


def test_generated_files_and_metas_are_fresh() -> None:
    stale = stale_files()
    assert stale == [], f"run `python -m unity_bridge.unity_codegen`; stale: {[str(p) for p in stale]}"


def test_check_mode_reports_a_stale_file(tmp_path) -> None:
    pkg = tmp_path / "unity"
    (pkg / "Runtime" / "Protocol" / "Generated").mkdir(parents=True)
    (pkg / "package.json").write_text("{}", encoding="utf-8")
    assert pkg / "Runtime" / "Protocol" / "Generated" / "Schemas.g.cs" in stale_files(pkg)
    for path, text in unity_codegen.render_all(pkg).items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    assert stale_files(pkg) == []
    (pkg / "orphan.cs.meta").write_text("x", encoding="utf-8")
    assert stale_files(pkg) == [pkg / "orphan.cs.meta"]


def test_every_message_type_has_a_class() -> None:
    from protocols.schema import message_types

    text = render_messages()
    for name in message_types():
        cls = "".join(p.capitalize() for p in name.split("_")) + "Msg"
        assert f"class {cls}" in text, name
        assert f'{{ "{name}", typeof({cls}) }}' in text


def test_protocol_layer_uses_neither_unity_nor_netmq() -> None:
    for path in PROTOCOL_DIR.rglob("*.cs"):
        text = path.read_text(encoding="utf-8")
        assert not re.search(r"^\s*using\s+(UnityEngine|NetMQ|AsyncIO)", text, re.M), path
    asmdef = json.loads((PROTOCOL_DIR / "Comanip.Headset.Protocol.asmdef").read_text(encoding="utf-8"))
    assert asmdef["noEngineReferences"] is True
    assert asmdef["precompiledReferences"] == ["Newtonsoft.Json.dll"]


def test_package_manifest() -> None:
    manifest = json.loads((PACKAGE_DIR / "package.json").read_text(encoding="utf-8"))
    assert manifest["name"] == "org.comanip.headset"
    assert manifest["unity"] == "2022.3"
    assert manifest["dependencies"]["com.unity.nuget.newtonsoft-json"].startswith("3.2.")


def test_meta_guids_are_unique() -> None:
    guids = [re.search(r"^guid: (\w+)$", m.read_text(encoding="utf-8"), re.M).group(1)
             for m in PACKAGE_DIR.rglob("*.meta")]
    assert len(guids) > 20
    assert len(guids) == len(set(guids))


def test_csharp_transport_settings_match_protocols_transport() -> None:
    from protocols.transport import REQUEST_OPTIONS, STREAM_OPTIONS, TRANSPORT_MAX_BYTES

    text = (PROTOCOL_DIR / "TransportSettings.cs").read_text(encoding="utf-8")
    consts = dict(re.findall(r"public const int (\w+) = ([^;]+);", text))
    assert int(consts["HeartbeatIvlMs"]) == REQUEST_OPTIONS.heartbeat_ivl_ms == STREAM_OPTIONS.heartbeat_ivl_ms
    assert int(consts["HeartbeatTimeoutMs"]) == REQUEST_OPTIONS.heartbeat_timeout_ms
    assert int(consts["HeartbeatTtlMs"]) == REQUEST_OPTIONS.heartbeat_ttl_ms
    assert consts["TransportMaxBytes"] == "4 * ProtocolConstants.MaxMessageBytes"
    assert TRANSPORT_MAX_BYTES == 4 * 64 * 1024
    assert int(consts["StreamReceiveHwm"]) == STREAM_OPTIONS.rcvhwm
    assert int(consts["RequestHwm"]) == REQUEST_OPTIONS.sndhwm == REQUEST_OPTIONS.rcvhwm
    assert int(consts["LingerMs"]) == REQUEST_OPTIONS.linger_ms
    assert int(consts["ReconnectIvlMs"]) == REQUEST_OPTIONS.reconnect_ivl_ms
    assert int(consts["ReconnectIvlMaxMs"]) == REQUEST_OPTIONS.reconnect_ivl_max_ms


def test_csharp_constants_match_the_python_codec() -> None:
    from protocols.codec import MAX_MESSAGE_BYTES, PROTOCOL_VERSION, SUPPORTED_VERSIONS

    text = (PROTOCOL_DIR / "ProtocolConstants.cs").read_text(encoding="utf-8")
    assert f"ProtocolVersion = {PROTOCOL_VERSION};" in text
    assert "MaxMessageBytes = 64 * 1024;" in text and MAX_MESSAGE_BYTES == 64 * 1024
    versions = re.search(r"new List<int> \{ ([\d, ]+) \}", text).group(1)
    assert tuple(int(v) for v in versions.split(",")) == SUPPORTED_VERSIONS


def test_csharp_link_defaults_follow_protocols_headset_rules() -> None:
    from protocols import headset_rules as rules

    text = (PROTOCOL_DIR / "HeadsetLink.cs").read_text(encoding="utf-8")
    opts = {k: int(v) for k, v in re.findall(r"public (?:long|int) (\w+) = (\d+)L?;", text)}
    assert opts["HelloTimeoutNs"] == opts["MaxRetryNs"] == rules.HELLO_RETRY_MS * 1_000_000
    assert opts["MinLinkTimeoutNs"] == rules.SERVER_SILENT_MS * 1_000_000
    assert opts["LinkTimeoutHeartbeats"] == 4
    assert opts["ClockBurstSize"] == rules.CLOCK_SYNC_BURST
    assert opts["ClockResyncNs"] == int(rules.CLOCK_SYNC_INTERVAL_S * 1e9)
    assert opts["ClockPingTimeoutNs"] == rules.CLOCK_PING_TIMEOUT_MS * 1_000_000
    assert rules.NOT_WELCOMED.startswith(re.search(r'NotWelcomed = "(\w+)"', text).group(1))
