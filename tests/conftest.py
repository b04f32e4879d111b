"""Shared fixtures.  Building an arm parses a URDF (example-robot-data arms take about a
second each), so the arms are built once per session.  Tests must not mutate them:
derive variants with ``with_friction`` / ``with_scaled_masses`` instead."""

import pytest

from dsmc_pin import Arm


@pytest.fixture(scope="session")
def paper_arm() -> Arm:
    """The paper's two-link arm (bundled URDF, g = 9.8 m/s², no friction)."""
    return Arm.paper()


@pytest.fixture(scope="session")
def ur5_arm() -> Arm:
    """example-robot-data's UR5 (6 revolute joints, Pinocchio's g = 9.81 m/s²)."""
    return Arm.from_example_robot_data("ur5")
