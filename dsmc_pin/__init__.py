"""dsmc-pin: fault-tolerant adaptive dynamic sliding-mode control of robot arms on Pinocchio."""

from .arm import Arm, ArmSource, example_robot_names
from .errors import (
    DimensionError,
    DsmcError,
    ModelError,
    ModelFileError,
    ParameterError,
    ResultFileError,
    ScenarioError,
    SimulationDiverged,
    UnknownNameError,
    ViewerError,
)
from .friction import JointFriction
from .urdf import PAPER_URDF

__version__ = "0.1.0"
