"""Shared fixtures. Warp runs on the CPU always and on cuda:0 when one is present."""

import numpy as np
import pytest
import warp as wp

from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots import SHIPPED_ROBOTS, RobotModel

wp.config.log_level = wp.LOG_WARNING
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


@pytest.fixture(scope="session")
def robots():
    return {name: RobotModel.from_mjcf(name) for name in SHIPPED_ROBOTS}


@pytest.fixture(scope="session")
def cpu_dynamics(robots):
    return {name: ArmDynamics(robot, "cpu") for name, robot in robots.items()}


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
