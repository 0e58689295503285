"""ATI Net F/T RDT: codec bytes, calibration, sequence accounting, and the client against the
simulated box over real UDP on 127.0.0.1."""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from typing import Any

import pytest
import yaml

from gateway.drivers.config import DEFAULT_PATH, NetFtConfig, parse_hardware_config
from gateway.drivers.netft_sim import SimulatedNetFtSensor
from protocols import netft as rdt

WAIT_S = 10.0


def netft_config(**overrides: Any) -> NetFtConfig:
    data = yaml.safe_load(DEFAULT_PATH.read_text())
    data["netft"].update({"stale_after_s": 0.5, "connect_timeout_s": 3.0, "sim_rate_hz": 200})
    data["netft"].update(overrides)
    return parse_hardware_config(data).netft


def wait_for(predicate: Callable[[], Any], timeout: float = WAIT_S) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError("condition not reached")


# ------------------------------------------------------------------------------- codec


def test_start_streaming_request_bytes() -> None:
    assert rdt.encode_request(rdt.RdtCommand.START_REALTIME_STREAMING) == bytes.fromhex("1234000200000000")
    assert rdt.encode_request(rdt.RdtCommand.SET_SOFTWARE_BIAS) == bytes.fromhex("1234004200000000")
    # every byte of sample_count is written (netft_utils repeats the low 16 bits)
    assert rdt.encode_request(0x0002, 0x00012345) == bytes.fromhex("1234000200012345")
    assert rdt.decode_request(bytes.fromhex("1234000000000000")) == (rdt.RdtCommand.STOP_STREAMING, 0)
    with pytest.raises(ValueError, match="header"):
        rdt.decode_request(bytes.fromhex("4321000200000000"))
    with pytest.raises(ValueError):
        rdt.encode_request(0x0002, 2**32)


def test_record_is_big_endian_36_bytes() -> None:
    buf = bytes.fromhex(
        "00000001" "0000abcd" "00000000"
        "000f4240" "fff0bdc0" "00000000" "00000064" "ffffff9c" "7fffffff"
    )
    record = rdt.decode_record(buf)
    assert record == rdt.RdtRecord(1, 0xABCD, 0, (1_000_000, -1_000_000, 0, 100, -100, 2**31 - 1))
    assert rdt.encode_record(record) == buf
    assert struct.unpack(">IIIiiiiii", buf)[3:] == record.counts
    with pytest.raises(ValueError, match="36"):
        rdt.decode_record(buf[:-1])


def test_calibration_counts_to_si() -> None:
    cal = rdt.Calibration(counts_per_force=1_000_000, counts_per_torque=1_000_000)
    assert cal.to_si((1_000_000, -2_500_000, 0, 500_000, 0, -1)) == (1.0, -2.5, 0.0, 0.5, 0.0, -1e-6)
    imperial = rdt.Calibration(counts_per_force=1000, counts_per_torque=1000, force_units="lbf", torque_units="lbf-in")
    fx, *_, tz = imperial.to_si((1000, 0, 0, 0, 0, 1000))
    assert fx == pytest.approx(4.4482216152605)
    assert tz == pytest.approx(0.1129848290276167)
    wrench = (12.5, -3.0, 40.0, 0.25, -0.5, 1.0)
    assert imperial.to_si(imperial.to_counts(wrench)) == pytest.approx(wrench, abs=1e-2)
    with pytest.raises(ValueError, match="counts_per_force"):
        rdt.Calibration(0, 1)
    with pytest.raises(ValueError, match="force_units"):
        rdt.Calibration(1, 1, force_units="newton")


def test_sequence_tracker() -> None:
    t = rdt.SequenceTracker()
    assert t.update(1).accept
    assert t.update(2) == rdt.SequenceVerdict(True, 0)
    assert t.update(5) == rdt.SequenceVerdict(True, 2)  # 3 and 4 lost
    assert not t.update(4).accept  # late arrival never overwrites newer data
    assert not t.update(5).accept  # duplicate
    assert (t.received, t.lost, t.out_of_order) == (3, 2, 2)
    t.last = 2**32 - 2
    assert t.update(2**32 - 1).lost == 0
    assert t.update(0) == rdt.SequenceVerdict(True, 0)  # wraps
    t.restart()
    assert t.update(1).accept  # a new start request restarts at 1


# ---------------------------------------------------------------------- client vs simulator


def test_streams_converted_wrench_over_udp() -> None:
    wrench = (1.5, -2.25, 30.0, 0.125, -0.5, 0.75)
    with SimulatedNetFtSensor(netft_config(), "robot", wrench_source=lambda t: wrench) as sensor:
        assert sensor.connect().ok
        host, _ = sensor.simulator.address
        assert host == "127.0.0.1"
        reading = wait_for(lambda: (r := sensor.read()).received >= 5 and r)
        assert reading.ok, reading.faults
        assert reading.wrench == pytest.approx(wrench, abs=1e-6)
        assert reading.sensor == "robot" and reading.status == 0 and reading.lost == 0
        assert reading.sample_t_ns > 0
        assert sensor.enable().ok and sensor.disable().ok  # a sensor has nothing to arm


def test_lost_packets_are_counted() -> None:
    drop = lambda seq: seq % 5 == 0  # noqa: E731
    with SimulatedNetFtSensor(netft_config(), "handle_left", drop=drop) as sensor:
        assert sensor.connect().ok
        reading = wait_for(lambda: (r := sensor.read()).received >= 40 and r)
        assert reading.rdt_sequence > 0
        assert reading.lost == reading.rdt_sequence // 5  # exactly the records the network ate
        assert reading.out_of_order == 0
        assert reading.received + reading.lost == reading.rdt_sequence


def test_bias_zeroes_the_current_load() -> None:
    load = [(0.0, 0.0, 25.0, 0.0, 1.0, 0.0)]
    with SimulatedNetFtSensor(netft_config(), "robot", wrench_source=lambda t: load[0]) as sensor:
        assert sensor.connect().ok
        wait_for(lambda: (w := sensor.read().wrench) and w[2] == pytest.approx(25.0))
        assert sensor.bias().ok
        wait_for(lambda: sensor.read().wrench == pytest.approx((0.0,) * 6, abs=1e-6))
        load[0] = (0.0, 0.0, 27.0, 0.0, 1.0, 0.0)
        reading = wait_for(lambda: (r := sensor.read()).wrench[2] == pytest.approx(2.0) and r)
        assert reading.wrench[4] == pytest.approx(0.0, abs=1e-6)


def test_stale_stream_is_a_fault_and_recovers() -> None:
    with SimulatedNetFtSensor(netft_config(stale_after_s=0.2), "robot") as sensor:
        assert sensor.connect().ok
        wait_for(lambda: sensor.read().ok)
        sensor.simulator.pause()
        reading = wait_for(lambda: (r := sensor.read()) and "stale" in {f.code for f in r.faults} and r)
        assert reading.wrench is not None  # the last value is kept, flagged stale
        sensor.simulator.resume()
        wait_for(lambda: sensor.read().ok)


def test_status_word_and_malformed_datagrams_are_faults() -> None:
    with SimulatedNetFtSensor(netft_config(), "handle_right") as sensor:
        assert sensor.connect().ok
        sensor.simulator.status = 0x80000001
        reading = wait_for(lambda: (r := sensor.read()).status and r)
        assert "sensor_status" in {f.code for f in reading.faults}
        sensor.simulator.status = 0
        sensor.simulator.send_raw(b"\x00" * 10)
        wait_for(lambda: "malformed" in {f.code for f in sensor.read().faults})


def test_no_sensor_is_reported_not_raised() -> None:
    import socket

    hole = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    hole.bind(("127.0.0.1", 0))  # a port that never answers
    port = hole.getsockname()[1]
    data = yaml.safe_load(DEFAULT_PATH.read_text())
    data["netft"].update({"backend": "netft", "connect_timeout_s": 0.2})
    data["netft"]["sensors"][0].update({"host": "127.0.0.1", "port": port})
    cfg = parse_hardware_config(data).netft
    from gateway.drivers.netft import NetFtSensor

    with NetFtSensor(cfg, "robot") as sensor:
        status = sensor.connect()
        assert not status.ok and status.faults[0].code == "stale"
        assert sensor.read().wrench is None
    hole.close()
