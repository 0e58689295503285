"""Device drivers of the gateway: one interface per kind, real and simulated back ends by name.

``BACKENDS[kind][name]`` is ``"module:Class"``; ``backend_class`` imports the
module only when that back end is chosen (python-can's lazy table), so the VIVE
back ends cost nothing unless configured. Every class is built as
``Class(config, *, clock=..., **hooks)`` with its section of the hardware
config (``gateway.drivers.config``); the simulated ones accept hooks for the
plant (a wrench or pose source).

Public interfaces live in ``gateway.drivers.base``.
"""

from __future__ import annotations

import importlib

from gateway.drivers.base import BackendUnavailableError, DriverError

BACKENDS: dict[str, dict[str, str]] = {
    "motors": {
        "odrive": "gateway.drivers.odrive:OdriveAxes",
        "odrive_sim": "gateway.drivers.odrive_sim:SimulatedOdriveAxes",
    },
    "pressure": {
        "mavlink_udp": "gateway.drivers.pneumatic:MavlinkPressureLink",
        "mavlink_udp_sim": "gateway.drivers.pneumatic_sim:SimulatedPressureLink",
    },
    "force_torque": {
        "netft": "gateway.drivers.netft:NetFtSensor",
        "netft_sim": "gateway.drivers.netft_sim:SimulatedNetFtSensor",
    },
    "poses": {
        "sim": "gateway.drivers.poses:SimulatedPoseSource",
        "libsurvive": "gateway.drivers.poses:LibsurvivePoseSource",
        "openvr": "gateway.drivers.poses:OpenVrPoseSource",
    },
}


def backend_class(kind: str, name: str) -> type:
    """The driver class registered as ``name`` for device ``kind``."""
    try:
        target = BACKENDS[kind][name]
    except KeyError:
        known = ", ".join(BACKENDS.get(kind, {})) or "none"
        raise DriverError(f"no {kind} back end named {name!r} (known: {known})") from None
    module_name, _, class_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise BackendUnavailableError(f"{kind} back end {name!r}: cannot import {module_name}: {exc}") from exc
    return getattr(module, class_name)


__all__ = ["BACKENDS", "backend_class"]
