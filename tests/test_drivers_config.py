"""The hardware configuration: the shipped robot.yaml, and every refusal naming file and field."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from gateway.drivers import BACKENDS, backend_class
from gateway.drivers.base import DriverError, ForceTorqueSensor, MotorAxes, PoseSource, PressureLink
from gateway.drivers.config import (
    DEFAULT_PATH,
    HardwareConfigError,
    load_hardware_config,
    parse_hardware_config,
    read_signing_key,
)

SHIPPED = yaml.safe_load(DEFAULT_PATH.read_text())


def edited(**sections) -> dict:
    data = copy.deepcopy(SHIPPED)
    for section, values in sections.items():
        data[section].update(values)
    return data


def refuse(data: dict, *fragments: str) -> str:
    with pytest.raises(HardwareConfigError) as info:
        parse_hardware_config(data)
    message = str(info.value)
    assert message.startswith("robot.yaml: ")
    for fragment in fragments:
        assert fragment in message
    return message


def test_shipped_config_is_simulated_loopback_and_within_budget() -> None:
    hw = load_hardware_config()
    assert hw.simulated and hw.source == DEFAULT_PATH
    assert [a.node_id for a in hw.odrive.axes] == list(range(8))
    assert {a.role for a in hw.odrive.axes} == {"wheel", "steer"}
    assert hw.odrive.bitrate == 1_000_000
    assert hw.odrive.bus_load() == pytest.approx(0.3348)  # 8 x 310 frames/s x 135 bits
    assert hw.odrive.bus_load(worst_case_stuffing=False) == pytest.approx(0.27528)
    assert {s.host for s in hw.netft.sensors} == {"127.0.0.1"}
    assert hw.pneumatic.controller_host == "127.0.0.1" and hw.pneumatic.max_pressure_pa == 200_000
    assert hw.swerve.wheel_radius == 0.0825 and len(hw.swerve.modules) == 4
    assert "swerve.wheel_radius" in hw.unmeasured


def test_odrive_default_bitrate_is_refused_with_the_arithmetic() -> None:
    message = refuse(edited(odrive={"bitrate": 250_000}), "odrive", "133.9%", "max_bus_load")
    assert "250000" in message
    refuse(edited(odrive={"bitrate": 500_000}), "67.0%")
    assert parse_hardware_config(edited(odrive={"bitrate": 500_000, "command_rate_hz": 100, "encoder_rate_ms": 20}))


@pytest.mark.parametrize(
    ("change", "fragments"),
    [
        ({"bitrate": 300_000}, ("odrive.bitrate", "CAN_BAUD")),
        ({"firmware": "0.4.12"}, ("odrive.firmware", "0.5.1")),
        ({"request_style": "dlc0", "firmware": "0.5.4"}, ("odrive.request_style", "RTR")),
        ({"watchdog_timeout_s": 0.005}, ("odrive.watchdog_timeout_s", "2/command_rate_hz")),
        ({"heartbeat_timeout_s": 0.15}, ("odrive.heartbeat_timeout_s",)),
        ({"interface": "socketcan"}, ("odrive.interface", "virtual")),
        ({"bogus": 1}, ("odrive", "unknown field", "bogus")),
    ],
)
def test_odrive_refusals(change: dict, fragments: tuple[str, ...]) -> None:
    refuse(edited(odrive=change), *fragments)


def test_axis_refusals() -> None:
    data = copy.deepcopy(SHIPPED)
    data["odrive"]["axes"][3]["node_id"] = 0
    refuse(data, "duplicate node_id [0]")
    data = copy.deepcopy(SHIPPED)
    data["odrive"]["axes"][1].pop("pos_max")
    refuse(data, "odrive.axes[1]", "pos_min < pos_max")
    data = copy.deepcopy(SHIPPED)
    data["odrive"]["axes"][0]["node_id"] = 64
    refuse(data, "odrive.axes[0].node_id", "0..63")
    data = copy.deepcopy(SHIPPED)
    data["odrive"]["axes"][0]["module"] = "middle"
    refuse(data, "front_left_wheel", "'middle' is not a swerve module")
    data = copy.deepcopy(SHIPPED)
    data["odrive"]["axes"][2]["board"] = 0
    refuse(data, "board 0 has more than the two axes")


def test_pneumatic_refusals_and_key_files(tmp_path: Path) -> None:
    refuse(edited(pneumatic={"backend": "mavlink_udp"}), "pneumatic.signing_key_file", "required")
    refuse(edited(pneumatic={"min_pressure_pa": 300_000}), "pneumatic.max_pressure_pa")
    refuse(edited(pneumatic={"controller_system_id": 1}), "different (system, component)")
    raw = tmp_path / "raw.key"
    raw.write_bytes(bytes(range(32)))
    hexed = tmp_path / "hex.key"
    hexed.write_text(bytes(range(32)).hex() + "\n")
    bad = tmp_path / "bad.key"
    bad.write_text("not a key")
    assert read_signing_key(raw) == read_signing_key(hexed) == bytes(range(32))
    with pytest.raises(HardwareConfigError, match="32 raw bytes or 64 hex"):
        read_signing_key(bad)
    with pytest.raises(HardwareConfigError, match="cannot read"):
        read_signing_key(tmp_path / "missing.key")
    hw = parse_hardware_config(edited(pneumatic={"backend": "mavlink_udp", "signing_key_file": str(hexed),
                                                 "controller_port": 14601}))
    assert hw.pneumatic.signing_key() == bytes(range(32))


def test_other_refusals(tmp_path: Path) -> None:
    data = copy.deepcopy(SHIPPED)
    data["unmeasured"].append("swerve.wheel_radus")
    refuse(data, "unmeasured", "wheel_radus")
    refuse(edited(poses={"backend": "openvr"}), "poses.trackers[0].serial")
    refuse(edited(netft={"backend": "usb"}), "netft.backend", "netft_sim")
    data = copy.deepcopy(SHIPPED)
    data["swerve"]["wheel_radius"] = -1
    refuse(data, "swerve", "wheel_radius")
    data = copy.deepcopy(SHIPPED)
    del data["pneumatic"]
    refuse(data, "pneumatic: required")
    bad = tmp_path / "bad.yaml"
    bad.write_text("odrive: [unclosed")
    with pytest.raises(HardwareConfigError, match="bad.yaml: not valid YAML"):
        load_hardware_config(bad)


def test_every_backend_resolves_to_its_interface() -> None:
    kinds = {"motors": MotorAxes, "pressure": PressureLink, "force_torque": ForceTorqueSensor, "poses": PoseSource}
    for kind, names in BACKENDS.items():
        for name in names:
            assert issubclass(backend_class(kind, name), kinds[kind])
    with pytest.raises(DriverError, match="known: odrive, odrive_sim"):
        backend_class("motors", "roboclaw")
