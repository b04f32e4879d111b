"""Shared fixtures.  Building an arm parses a URDF (example-robot-data arms take about a
second each), so the arms are built once per session.  Tests must not mutate them:
derive variants with ``with_friction`` / ``with_scaled_masses`` instead."""

import importlib.util
import os
import sys
from pathlib import Path

import pytest


def _test_the_installed_package() -> None:
    """``python -m pytest`` puts the current folder first on sys.path (``pytest`` does not):
    from the repository root the source tree would then shadow an installed package,
    which has what the tree lacks (the URDFs as ``dsmc_pin.urdf_data``, the compiled
    bridge).  When dsmc_pin is installed, drop the root so that both commands test it;
    from a checkout that is not installed, or with the root on PYTHONPATH (asked for),
    keep it."""
    root = Path(__file__).resolve().parents[1]

    def is_root(entry: str) -> bool:
        try:
            return Path(entry or os.curdir).resolve() == root
        except OSError:
            return False

    if any(is_root(p) for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p):
        return
    kept = [p for p in sys.path if not is_root(p)]
    if len(kept) == len(sys.path) or "dsmc_pin" in sys.modules:
        return
    saved = sys.path[:]
    sys.path[:] = kept
    importlib.invalidate_caches()
    if importlib.util.find_spec("dsmc_pin") is None:
        sys.path[:] = saved


_test_the_installed_package()

from dsmc_pin import Arm  # noqa: E402 - after the sys.path fix above


@pytest.fixture(scope="session")
def paper_arm() -> Arm:
    """The paper's two-link arm (bundled URDF, g = 9.8 m/s², no friction)."""
    return Arm.paper()


@pytest.fixture(scope="session")
def ur5_arm() -> Arm:
    """example-robot-data's UR5 (6 revolute joints, Pinocchio's g = 9.81 m/s²)."""
    return Arm.from_example_robot_data("ur5")
