"""Typed hardware configuration of the gateway's drivers, loaded once from YAML.

``load_hardware_config(path)`` reads ``gateway/robot.yaml`` (or a lab's copy)
into frozen dataclasses and checks everything a driver relies on before any
device is touched: node IDs unique and 6-bit, the CAN bus budget (worst-case
bit stuffing) under ``max_bus_load``, command period shorter than the ODrive
watchdog, pressure limits ordered, signing key present for the real pressure
link. A bad value raises ``HardwareConfigError`` naming the file and the field
(``robot.yaml: odrive.axes[3].node_id: ...``).

The file's ``swerve`` section (gear ratios, wheel radius, module positions) is
built into ``gateway.config.SwerveGeometry`` here too, so the whole file is
typed at load; that dataclass belongs to the kinematics.

Keys listed under ``unmeasured`` are placeholders that must be measured on the
robot; the loader checks each names a real key and keeps the list so the
gateway can warn whenever a real back end runs with them.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from protocols.netft import FORCE_UNITS, RDT_PORT, TORQUE_UNITS
from protocols.odrive_can import NODE_ID_MAX, Firmware, bus_load

DEFAULT_PATH = Path(__file__).resolve().parent.parent / "robot.yaml"


class HardwareConfigError(ValueError):
    """A hardware setting is missing, unknown or unsafe; the message names file and field."""


# ----------------------------------------------------------------------------- reading


class _Section:
    """One mapping of the YAML file, read field by field with its path in every error."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, Mapping):
            raise HardwareConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
        self.data = dict(data)
        self.where = where
        self.used: set[str] = set()

    def at(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def _get(self, key: str, default: Any, required: bool) -> Any:
        self.used.add(key)
        if self.data.get(key) is None:
            if required:
                raise HardwareConfigError(f"{self.at(key)}: required")
            return default
        return self.data[key]

    def text(self, key: str, default: str | None = None, *, choices: tuple[str, ...] | None = None) -> str:
        value = self._get(key, default, default is None)
        if not isinstance(value, str) or not value:
            raise HardwareConfigError(f"{self.at(key)}: expected a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            raise HardwareConfigError(f"{self.at(key)}: {value!r} is not one of {', '.join(choices)}")
        return value

    def optional_text(self, key: str) -> str | None:
        value = self._get(key, None, False)
        if value is not None and (not isinstance(value, str) or not value):
            raise HardwareConfigError(f"{self.at(key)}: expected a non-empty string or null, got {value!r}")
        return value

    def number(self, key: str, default: float | None = None, *, lo: float | None = None,
               hi: float | None = None, positive: bool = False) -> float:
        value = self._get(key, default, default is None)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise HardwareConfigError(f"{self.at(key)}: expected a finite number, got {value!r}")
        if positive and not value > 0:
            raise HardwareConfigError(f"{self.at(key)}: must be > 0, got {value!r}")
        if lo is not None and value < lo:
            raise HardwareConfigError(f"{self.at(key)}: must be >= {lo}, got {value!r}")
        if hi is not None and value > hi:
            raise HardwareConfigError(f"{self.at(key)}: must be <= {hi}, got {value!r}")
        return float(value)

    def optional_number(self, key: str, *, positive: bool = False) -> float | None:
        if self.data.get(key) is None:
            self.used.add(key)
            return None
        return self.number(key, positive=positive)

    def integer(self, key: str, default: int | None = None, *, lo: int | None = None, hi: int | None = None) -> int:
        value = self._get(key, default, default is None)
        if isinstance(value, bool) or not isinstance(value, int):
            raise HardwareConfigError(f"{self.at(key)}: expected an integer, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise HardwareConfigError(f"{self.at(key)}: {value} is outside {lo}..{hi}")
        return value

    def section(self, key: str, *, optional: bool = False) -> _Section:
        value = self._get(key, {} if optional else None, not optional)
        return _Section(value, self.at(key))

    def items(self, key: str) -> list[_Section]:
        value = self._get(key, None, True)
        if not isinstance(value, list) or not value:
            raise HardwareConfigError(f"{self.at(key)}: expected a non-empty list")
        return [_Section(item, f"{self.at(key)}[{i}]") for i, item in enumerate(value)]

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise HardwareConfigError(f"{self.where or 'top level'}: unknown field(s) {', '.join(unknown)}")


def _fail(where: str, message: str) -> None:
    raise HardwareConfigError(f"{where}: {message}")


# ------------------------------------------------------------------------------- ODrive

ODRIVE_BACKENDS = ("odrive", "odrive_sim")
CONTROL_MODES = ("velocity", "position")
INPUT_MODES = ("passthrough", "vel_ramp", "pos_filter", "trap_traj")
ROLES = ("wheel", "steer")


@dataclass(frozen=True)
class OdriveAxisConfig:
    """One ODrive axis = one CAN node. Limits are the driver's last-resort clamps."""

    name: str
    node_id: int
    board: int  # ODrive board index; the two axes of a board share Clear_Errors and Reboot
    module: str  # swerve module name, e.g. front_left
    role: str  # wheel (hub motor) | steer (castor motor)
    control: str  # velocity | position
    input_mode: str
    vel_limit: float  # turn/s: |input_vel| and |vel_ff| are clamped to this
    pos_min: float | None = None  # turn, position axes: the wire-wrap hard stops
    pos_max: float | None = None
    current_limit: float | None = None  # A; sent with Set_Limits on enable when given


@dataclass(frozen=True)
class OdriveSimConfig:
    """Simulated ODrive physics (on the robot these are the ODrive's own settings)."""

    vel_ramp_rate: float = 4.0  # turn/s², controller.config.vel_ramp_rate
    accel_limit: float = 50.0  # turn/s², how fast a PASSTHROUGH velocity step is followed
    pos_gain: float = 20.0  # (turn/s)/turn, controller.config.pos_gain
    wheel_coast_decel: float = 4.0  # turn/s² a disarmed hub wheel slows at (it rolls out)
    steer_coast_decel: float = 200.0  # turn/s² a disarmed castor motor slows at (20:1 gearbox friction)


@dataclass(frozen=True)
class OdriveConfig:
    backend: str
    interface: str  # python-can interface name (socketcan on the robot, virtual in simulation)
    channel: str
    bitrate: int
    firmware: Firmware
    heartbeat_rate_ms: int
    encoder_rate_ms: int
    command_rate_hz: float
    watchdog_timeout_s: float
    heartbeat_timeout_s: float
    encoder_timeout_s: float
    connect_timeout_s: float
    enable_timeout_s: float
    max_bus_load: float
    request_style: str  # rtr | dlc0 (DLC-0 getters need firmware 0.5.5+)
    axes: tuple[OdriveAxisConfig, ...]
    sim: OdriveSimConfig = field(default_factory=OdriveSimConfig)

    def axis(self, name: str) -> OdriveAxisConfig:
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(name)

    def frames_per_s(self) -> dict[int, float]:
        """Cyclic traffic by data length: setpoints + encoder estimates + heartbeats (all 8 bytes)."""
        n = len(self.axes)
        per_axis = self.command_rate_hz
        if self.encoder_rate_ms:
            per_axis += 1000.0 / self.encoder_rate_ms
        if self.heartbeat_rate_ms:
            per_axis += 1000.0 / self.heartbeat_rate_ms
        return {8: n * per_axis}

    def bus_load(self, *, worst_case_stuffing: bool = True) -> float:
        return bus_load(self.frames_per_s(), self.bitrate, worst_case_stuffing=worst_case_stuffing)


def _odrive(s: _Section) -> OdriveConfig:
    backend = s.text("backend", choices=ODRIVE_BACKENDS)
    interface = s.text("interface")
    if backend == "odrive_sim" and interface != "virtual":
        _fail(s.at("interface"), "the odrive_sim back end runs on python-can's 'virtual' interface")
    try:
        firmware = Firmware.parse(s.text("firmware"))
    except ValueError as exc:
        raise HardwareConfigError(f"{s.at('firmware')}: {exc}") from None
    bitrate = s.integer("bitrate")
    if bitrate not in (125_000, 250_000, 500_000, 1_000_000):
        _fail(s.at("bitrate"), f"{bitrate} is not an ODrive CAN_BAUD (125000, 250000, 500000, 1000000)")
    request_style = s.text("request_style", "rtr", choices=("rtr", "dlc0"))
    if request_style == "dlc0" and firmware < Firmware(0, 5, 5):
        _fail(s.at("request_style"), f"firmware {firmware} answers getters only to RTR frames")
    axes: list[OdriveAxisConfig] = []
    for a in s.items("axes"):
        control = a.text("control", choices=CONTROL_MODES)
        axis = OdriveAxisConfig(
            name=a.text("name"),
            node_id=a.integer("node_id", lo=0, hi=NODE_ID_MAX),
            board=a.integer("board", lo=0),
            module=a.text("module"),
            role=a.text("role", choices=ROLES),
            control=control,
            input_mode=a.text("input_mode", choices=INPUT_MODES),
            vel_limit=a.number("vel_limit", positive=True),
            pos_min=a.optional_number("pos_min"),
            pos_max=a.optional_number("pos_max"),
            current_limit=a.optional_number("current_limit", positive=True),
        )
        a.done()
        if control == "position":
            if axis.pos_min is None or axis.pos_max is None or not axis.pos_min < axis.pos_max:
                _fail(a.where, "a position axis needs pos_min < pos_max (its wire-wrap stops, turns)")
            if axis.input_mode not in ("passthrough", "pos_filter", "trap_traj"):
                _fail(a.at("input_mode"), f"{axis.input_mode} is not a position input mode")
        elif axis.input_mode not in ("passthrough", "vel_ramp"):
            _fail(a.at("input_mode"), f"{axis.input_mode} is not a velocity input mode")
        axes.append(axis)
    for key in ("name", "node_id"):
        values = [getattr(a, key) for a in axes]
        dup = sorted({v for v in values if values.count(v) > 1}, key=str)
        if dup:
            _fail(s.at("axes"), f"duplicate {key} {dup}")
    for board in {a.board for a in axes}:
        if sum(a.board == board for a in axes) > 2:
            _fail(s.at("axes"), f"board {board} has more than the two axes an ODrive v3 drives")
    sim = s.section("sim", optional=True)
    sim_cfg = OdriveSimConfig(
        vel_ramp_rate=sim.number("vel_ramp_rate", 4.0, positive=True),
        accel_limit=sim.number("accel_limit", 50.0, positive=True),
        pos_gain=sim.number("pos_gain", 20.0, positive=True),
        wheel_coast_decel=sim.number("wheel_coast_decel", 4.0, positive=True),
        steer_coast_decel=sim.number("steer_coast_decel", 200.0, positive=True),
    )
    sim.done()
    cfg = OdriveConfig(
        backend=backend,
        interface=interface,
        channel=s.text("channel"),
        bitrate=bitrate,
        firmware=firmware,
        heartbeat_rate_ms=s.integer("heartbeat_rate_ms", lo=1),
        encoder_rate_ms=s.integer("encoder_rate_ms", lo=0),
        command_rate_hz=s.number("command_rate_hz", positive=True),
        watchdog_timeout_s=s.number("watchdog_timeout_s", positive=True),
        heartbeat_timeout_s=s.number("heartbeat_timeout_s", positive=True),
        encoder_timeout_s=s.number("encoder_timeout_s", positive=True),
        connect_timeout_s=s.number("connect_timeout_s", positive=True),
        enable_timeout_s=s.number("enable_timeout_s", positive=True),
        max_bus_load=s.number("max_bus_load", 0.5, positive=True, hi=1.0),
        request_style=request_style,
        axes=tuple(axes),
        sim=sim_cfg,
    )
    s.done()
    if 2.0 / cfg.command_rate_hz > cfg.watchdog_timeout_s:
        _fail(s.at("watchdog_timeout_s"), f"{cfg.watchdog_timeout_s} s would trip after two missed setpoints at "
              f"{cfg.command_rate_hz} Hz; it must exceed 2/command_rate_hz = {2.0 / cfg.command_rate_hz:.4f} s")
    if cfg.heartbeat_timeout_s <= 2 * cfg.heartbeat_rate_ms / 1000.0:
        _fail(s.at("heartbeat_timeout_s"), "must exceed two heartbeat periods, or one late heartbeat is a fault")
    if cfg.encoder_rate_ms and cfg.encoder_timeout_s <= 2 * cfg.encoder_rate_ms / 1000.0:
        _fail(s.at("encoder_timeout_s"), "must exceed two encoder periods")
    if cfg.enable_timeout_s <= cfg.heartbeat_rate_ms / 1000.0:
        _fail(s.at("enable_timeout_s"), "must exceed one heartbeat period (closed loop is confirmed by heartbeat)")
    load = cfg.bus_load()
    if load > cfg.max_bus_load:
        _fail(s.where, (
            f"worst-case CAN load {load:.1%} of {bitrate} bit/s exceeds max_bus_load {cfg.max_bus_load:.0%} "
            f"({len(axes)} axes x ({cfg.command_rate_hz:g} Hz setpoints + cyclic feedback)); raise bitrate "
            "or lower command_rate_hz / encoder_rate_ms (docs/hardware.md, bus budget)"
        ))
    return cfg


# ---------------------------------------------------------------------------- pneumatic

PNEUMATIC_BACKENDS = ("mavlink_udp", "mavlink_udp_sim")
PRESSURE_ACTIONS = ("hold", "vent")


@dataclass(frozen=True)
class PneumaticSimConfig:
    tau_s: float = 0.08  # first-order time constant of a chamber
    supply_pressure_pa: float = 210_000.0  # regulator output (~200 kPa in the paper)
    state_rate_hz: float = 100.0  # PRESSURE_STATE per joint
    command_timeout_s: float = 0.5
    timeout_action: str = "hold"


@dataclass(frozen=True)
class PneumaticConfig:
    backend: str
    controller_host: str
    controller_port: int
    local_host: str
    local_port: int
    system_id: int
    component_id: int
    controller_system_id: int
    controller_component_id: int
    link_id: int
    signing_key_file: str | None
    joints: tuple[str, ...]
    chambers: int
    min_pressure_pa: float
    max_pressure_pa: float
    command_rate_hz: float
    heartbeat_rate_hz: float
    state_timeout_s: float
    connect_timeout_s: float
    disable_action: str
    sim: PneumaticSimConfig = field(default_factory=PneumaticSimConfig)

    def signing_key(self, base: Path | None = None) -> bytes | None:
        """The 32-byte key from ``signing_key_file`` (32 raw bytes or 64 hex digits)."""
        if self.signing_key_file is None:
            return None
        path = Path(os.path.expanduser(self.signing_key_file))
        if not path.is_absolute() and base is not None:
            path = base / path
        return read_signing_key(path)


def read_signing_key(path: Path) -> bytes:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise HardwareConfigError(f"pneumatic.signing_key_file: cannot read {path}: {exc.strerror}") from None
    if len(raw) == 32:
        return raw
    text = raw.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise HardwareConfigError(
            f"pneumatic.signing_key_file: {path} must hold 32 raw bytes or 64 hex digits"
        )
    return key


def _pneumatic(s: _Section) -> PneumaticConfig:
    backend = s.text("backend", choices=PNEUMATIC_BACKENDS)
    key_file = s.optional_text("signing_key_file")
    if backend == "mavlink_udp" and key_file is None:
        _fail(s.at("signing_key_file"), "required for the real link (message signing is always on)")
    joints = s._get("joints", None, True)
    if not isinstance(joints, list) or not joints or not all(isinstance(j, str) and j for j in joints):
        _fail(s.at("joints"), "expected a non-empty list of joint names")
    if len(set(joints)) != len(joints):
        _fail(s.at("joints"), f"duplicate joint names {joints}")
    sim = s.section("sim", optional=True)
    sim_cfg = PneumaticSimConfig(
        tau_s=sim.number("tau_s", 0.08, positive=True),
        supply_pressure_pa=sim.number("supply_pressure_pa", 210_000.0, positive=True),
        state_rate_hz=sim.number("state_rate_hz", 100.0, positive=True),
        command_timeout_s=sim.number("command_timeout_s", 0.5, positive=True),
        timeout_action=sim.text("timeout_action", "hold", choices=PRESSURE_ACTIONS),
    )
    sim.done()
    cfg = PneumaticConfig(
        backend=backend,
        controller_host=s.text("controller_host"),
        controller_port=s.integer("controller_port", lo=0, hi=65535),
        local_host=s.text("local_host", "127.0.0.1"),
        local_port=s.integer("local_port", 0, lo=0, hi=65535),
        system_id=s.integer("system_id", lo=1, hi=255),
        component_id=s.integer("component_id", lo=1, hi=255),
        controller_system_id=s.integer("controller_system_id", lo=1, hi=255),
        controller_component_id=s.integer("controller_component_id", lo=1, hi=255),
        link_id=s.integer("link_id", 0, lo=0, hi=255),
        signing_key_file=key_file,
        joints=tuple(joints),
        chambers=s.integer("chambers", 4, lo=4, hi=4),
        min_pressure_pa=s.number("min_pressure_pa", lo=0.0),
        max_pressure_pa=s.number("max_pressure_pa", positive=True),
        command_rate_hz=s.number("command_rate_hz", positive=True),
        heartbeat_rate_hz=s.number("heartbeat_rate_hz", positive=True),
        state_timeout_s=s.number("state_timeout_s", positive=True),
        connect_timeout_s=s.number("connect_timeout_s", 1.0, positive=True),
        disable_action=s.text("disable_action", "hold", choices=PRESSURE_ACTIONS),
        sim=sim_cfg,
    )
    s.done()
    if backend == "mavlink_udp" and cfg.controller_port == 0:
        _fail(s.at("controller_port"), "the real link needs the bridge's port")
    if (cfg.system_id, cfg.component_id) == (cfg.controller_system_id, cfg.controller_component_id):
        _fail(s.at("controller_system_id"), "gateway and controller need different (system, component) IDs")
    if not cfg.min_pressure_pa < cfg.max_pressure_pa:
        _fail(s.at("max_pressure_pa"), "must exceed min_pressure_pa")
    if backend == "mavlink_udp_sim" and cfg.state_timeout_s * sim_cfg.state_rate_hz < 2:
        _fail(s.at("state_timeout_s"), "must cover at least two state periods")
    return cfg


# -------------------------------------------------------------------------------- F/T

NETFT_BACKENDS = ("netft", "netft_sim")


@dataclass(frozen=True)
class NetFtSensorConfig:
    name: str
    host: str
    port: int
    counts_per_force: float  # cfgcpf of this sensor's active calibration
    counts_per_torque: float  # cfgcpt
    force_units: str
    torque_units: str


@dataclass(frozen=True)
class NetFtConfig:
    backend: str
    local_host: str
    stale_after_s: float
    connect_timeout_s: float
    sim_rate_hz: float
    sensors: tuple[NetFtSensorConfig, ...]

    def sensor(self, name: str) -> NetFtSensorConfig:
        for sensor in self.sensors:
            if sensor.name == name:
                return sensor
        raise KeyError(name)


def _netft(s: _Section) -> NetFtConfig:
    backend = s.text("backend", choices=NETFT_BACKENDS)
    sensors = []
    for item in s.items("sensors"):
        sensors.append(
            NetFtSensorConfig(
                name=item.text("name"),
                host=item.text("host"),
                port=item.integer("port", RDT_PORT, lo=0, hi=65535),
                counts_per_force=item.number("counts_per_force", positive=True),
                counts_per_torque=item.number("counts_per_torque", positive=True),
                force_units=item.text("force_units", "N", choices=tuple(FORCE_UNITS)),
                torque_units=item.text("torque_units", "N-m", choices=tuple(TORQUE_UNITS)),
            )
        )
        item.done()
    names = [x.name for x in sensors]
    if len(set(names)) != len(names):
        _fail(s.at("sensors"), f"duplicate sensor names {names}")
    cfg = NetFtConfig(
        backend=backend,
        local_host=s.text("local_host", "127.0.0.1"),
        stale_after_s=s.number("stale_after_s", positive=True),
        connect_timeout_s=s.number("connect_timeout_s", positive=True),
        sim_rate_hz=s.number("sim_rate_hz", 250.0, positive=True),
        sensors=tuple(sensors),
    )
    s.done()
    return cfg


# ------------------------------------------------------------------------------ poses

POSE_BACKENDS = ("sim", "libsurvive", "openvr")


@dataclass(frozen=True)
class TrackerConfig:
    name: str
    serial: str | None  # the tracker's serial (LHR-…), None in simulation


@dataclass(frozen=True)
class PoseConfig:
    backend: str
    stale_after_s: float
    trackers: tuple[TrackerConfig, ...]
    # T_world_tracking as (x, y, z, qx, qy, qz, qw): the lighthouse tracking space in the
    # study's world frame, measured at setup (docs/hardware.md).
    world_from_tracking: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def _poses(s: _Section) -> PoseConfig:
    backend = s.text("backend", choices=POSE_BACKENDS)
    trackers = []
    for item in s.items("trackers"):
        trackers.append(TrackerConfig(item.text("name"), item.optional_text("serial")))
        item.done()
        if backend != "sim" and trackers[-1].serial is None:
            _fail(item.at("serial"), f"the {backend} back end finds trackers by serial")
    names = [t.name for t in trackers]
    if len(set(names)) != len(names):
        _fail(s.at("trackers"), f"duplicate tracker names {names}")
    world = s._get("world_from_tracking", [0, 0, 0, 0, 0, 0, 1], False)
    if (not isinstance(world, list) or len(world) != 7
            or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in world)
            or math.hypot(*world[3:]) < 1e-6):
        _fail(s.at("world_from_tracking"), "expected [x, y, z, qx, qy, qz, qw] with a non-zero quaternion")
    cfg = PoseConfig(backend, s.number("stale_after_s", positive=True), tuple(trackers), tuple(float(v) for v in world))
    s.done()
    return cfg


# ------------------------------------------------------------------------------ whole file


@dataclass(frozen=True)
class HardwareConfig:
    odrive: OdriveConfig
    pneumatic: PneumaticConfig
    netft: NetFtConfig
    poses: PoseConfig
    swerve: Any  # gateway.config.SwerveGeometry
    unmeasured: tuple[str, ...]
    source: Path | None = None

    @property
    def simulated(self) -> bool:
        return all(b.endswith("sim") for b in (self.odrive.backend, self.pneumatic.backend, self.netft.backend, self.poses.backend))


def _swerve(s: _Section) -> Any:
    from gateway.config import ConfigError, ModuleGeometry, SwerveGeometry, WrapStrategy

    modules = []
    for item in s.items("modules"):
        try:
            modules.append(ModuleGeometry(**item.data))
        except (TypeError, ConfigError) as exc:
            raise HardwareConfigError(f"{item.where}: {exc}") from None
    s.used.add("modules")
    kwargs = {k: v for k, v in s.data.items() if k != "modules"}
    if "strategy" in kwargs:
        try:
            kwargs["strategy"] = WrapStrategy(kwargs["strategy"])
        except ValueError:
            raise HardwareConfigError(f"{s.at('strategy')}: {kwargs['strategy']!r} is not one of "
                                      f"{[w.value for w in WrapStrategy]}") from None
    try:
        return SwerveGeometry(modules=tuple(modules), **kwargs)
    except (TypeError, ConfigError) as exc:
        raise HardwareConfigError(f"{s.where}: {exc}") from None


def _lookup(data: Mapping[str, Any], dotted: str) -> bool:
    node: Any = data
    for part in dotted.split("."):
        if isinstance(node, list):
            matches = [item for item in node if isinstance(item, Mapping) and item.get("name") == part]
            if len(matches) != 1:
                return False
            node = matches[0]
        elif isinstance(node, Mapping) and part in node:
            node = node[part]
        else:
            return False
    return True


def parse_hardware_config(data: Any, where: str = "robot.yaml", source: Path | None = None) -> HardwareConfig:
    """Build and check the whole configuration from an already-parsed YAML document."""
    top = _Section(data, "")
    try:
        odrive = _odrive(top.section("odrive"))
        pneumatic = _pneumatic(top.section("pneumatic"))
        netft = _netft(top.section("netft"))
        poses = _poses(top.section("poses"))
        swerve = _swerve(top.section("swerve"))
        unmeasured = top._get("unmeasured", [], False)
        if not isinstance(unmeasured, list) or not all(isinstance(u, str) for u in unmeasured):
            _fail("unmeasured", "expected a list of dotted keys")
        for key in unmeasured:
            if not _lookup(top.data, key):
                _fail("unmeasured", f"{key!r} names no key of this file")
        top.done()
        swerve_modules = {m.name for m in swerve.modules}
        for axis in odrive.axes:
            if axis.module not in swerve_modules:
                _fail(f"odrive.axes[{axis.name}].module", f"{axis.module!r} is not a swerve module {sorted(swerve_modules)}")
    except HardwareConfigError as exc:
        raise HardwareConfigError(f"{where}: {exc}") from None
    return HardwareConfig(odrive, pneumatic, netft, poses, swerve, tuple(unmeasured), source)


def load_hardware_config(path: str | os.PathLike[str] | None = None) -> HardwareConfig:
    """Read and check a hardware YAML file (default: the shipped ``gateway/robot.yaml``)."""
    path = Path(path) if path is not None else DEFAULT_PATH
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise HardwareConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise HardwareConfigError(f"{path}: not valid YAML: {exc}") from None
    return parse_hardware_config(data, where=path.name, source=path)
