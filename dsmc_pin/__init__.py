"""dsmc-pin: fault-tolerant adaptive dynamic sliding-mode control of robot arms on Pinocchio.

The package face: the arm, the error hierarchy, the bundled paper URDF and the
version.  Controllers, faults, references, disturbances, the simulator, results,
scenarios, plots, replays and campaigns live in their own modules
(``dsmc_pin.controllers``, ``dsmc_pin.simulation``, ...).
"""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

from .arm import Arm, ArmSource, example_robot_names
from .errors import (
    DimensionError,
    DsmcError,
    ModelError,
    ModelFileError,
    OutputError,
    ParameterError,
    ResultFileError,
    ScenarioError,
    SimulationDiverged,
    UnknownNameError,
    ViewerError,
)
from .floating import FloatingBaseArm  # a kind of Arm: importing it enters base="free-floating" in the builders
from .friction import JointFriction
from .urdf import PAPER_URDF

try:
    __version__ = _version("dsmc-pin")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = [
    "Arm",
    "ArmSource",
    "FloatingBaseArm",
    "example_robot_names",
    "JointFriction",
    "PAPER_URDF",
    "DsmcError",
    "ModelError",
    "ModelFileError",
    "DimensionError",
    "ParameterError",
    "UnknownNameError",
    "ScenarioError",
    "ResultFileError",
    "OutputError",
    "ViewerError",
    "SimulationDiverged",
    "__version__",
]
