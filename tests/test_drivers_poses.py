"""Pose sources: the simulated source fed by a plant callable, staleness, the VIVE frame
conversions (pure), and the clear error when an optional VIVE package is missing."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import yaml

from gateway.drivers import backend_class
from gateway.drivers.base import BackendUnavailableError, NotConnectedError
from gateway.drivers.config import DEFAULT_PATH, PoseConfig, parse_hardware_config
from gateway.drivers.poses import SimulatedPoseSource, libsurvive_to_pose, openvr_matrix_to_pose, world_pose
from gateway.kinematics.frames import Pose, quat_from_yaw


def pose_config(**overrides) -> PoseConfig:
    data = yaml.safe_load(DEFAULT_PATH.read_text())
    data["poses"].update(overrides)
    return parse_hardware_config(data).poses


class FakeClock:
    def __init__(self) -> None:
        self.t = 1_000_000_000

    def __call__(self) -> int:
        return self.t


def test_simulated_source_reports_plant_poses_and_staleness() -> None:
    clock = FakeClock()
    visible = {"base": Pose.from_xy_yaw(0.0, 0.0, 0.0), "end_effector": Pose.from_xy_yaw(0.8, 0.1, 0.2, z=1.0)}
    source = SimulatedPoseSource(pose_config(stale_after_s=0.1), clock=clock, pose_source=lambda t: dict(visible))
    with pytest.raises(NotConnectedError):
        source.read()
    with source:
        assert source.connect().ok
        reading = source.read()
        assert set(reading.poses) == {"base", "end_effector"}
        assert np.allclose(reading.poses["end_effector"].pose.position, [0.8, 0.1, 1.0])
        assert reading.poses["base"].t_ns == clock.t
        not_seen = {f.source for f in reading.faults if f.code == "not_seen"}
        assert not_seen == {"link_1", "link_2", "cmo_left", "cmo_right"}
        del visible["end_effector"]  # occluded
        clock.t += 50_000_000
        assert "end_effector" not in {f.source for f in source.read().faults}
        clock.t += 100_000_000
        reading = source.read()
        assert [f.source for f in reading.faults if f.code == "stale"] == ["end_effector"]
        assert reading.poses["end_effector"].t_ns == clock.t - 150_000_000  # last known, with its age


def test_a_failing_plant_is_a_fault_not_a_crash() -> None:
    def broken(_t: int):
        raise RuntimeError("plant diverged")

    with SimulatedPoseSource(pose_config(), pose_source=broken) as source:
        source.connect()
        assert "source_error" in {f.code for f in source.read().faults}


def test_openvr_axes_to_z_up() -> None:
    # 1 m in front of the standing origin (-z in OpenVR), 1.2 m up (+y), no rotation
    pose = openvr_matrix_to_pose([[1, 0, 0, 0.0], [0, 1, 0, 1.2], [0, 0, 1, -1.0]])
    assert np.allclose(pose.position, [1.0, 0.0, 1.2])
    assert np.allclose(pose.quaternion, [0, 0, 0, 1])
    right = openvr_matrix_to_pose([[1, 0, 0, 0.5], [0, 1, 0, 0.0], [0, 0, 1, 0.0]])
    assert np.allclose(right.position, [0.0, -0.5, 0.0])  # OpenVR +x is our right = -y
    # +90 degrees about OpenVR's up (y) is +90 degrees of yaw about our up (z)
    c, s = math.cos(math.pi / 2), math.sin(math.pi / 2)
    turned = openvr_matrix_to_pose([[c, 0, s, 0.0], [0, 1, 0, 0.0], [-s, 0, c, 0.0]])
    assert np.allclose(turned.quaternion, quat_from_yaw(math.pi / 2), atol=1e-12)


def test_libsurvive_quaternion_order_and_world_alignment() -> None:
    q = quat_from_yaw(0.3)  # x, y, z, w
    pose = libsurvive_to_pose([1.0, 2.0, 0.5], [q[3], q[0], q[1], q[2]])
    assert np.allclose(pose.quaternion, q)
    world = world_pose([10.0, 0.0, 0.0, *quat_from_yaw(math.pi)])
    moved = world * pose
    assert np.allclose(moved.position, [9.0, -2.0, 0.5])


@pytest.mark.parametrize(("backend", "module"), [("libsurvive", "pysurvive"), ("openvr", "openvr")])
def test_missing_vive_package_is_a_clear_error(backend: str, module: str) -> None:
    if importlib.util.find_spec(module) is not None:
        pytest.skip(f"{module} is installed here")
    cls = backend_class("poses", backend)
    cfg = pose_config()
    with pytest.raises(BackendUnavailableError, match=rf"{module}.*pip install 'comanip\[vive-"):
        cls(cfg)
