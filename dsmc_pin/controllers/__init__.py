"""Controllers: the paper's law as printed, the corrected adaptive DSMC, and baselines.

``make_controller(name, arm, **gains)`` builds one by name; :data:`CONTROLLERS` maps
every name (built-in, registered with :func:`register_controller` or
:func:`register_preset`, or declared by an installed package in the entry-point group
``dsmc_pin.controllers``) to its class or preset.

=============== =================================================================
name            what
=============== =================================================================
dsmc            corrected adaptive dynamic sliding mode (the default)
dsmc-noadapt    the same with adaptation off
ctc-pid+obs     ablation: dsmc without the estimator nor the sliding-mode term
ctc-pid+est     ablation: dsmc without the sliding-mode term (ctc-pid's loop + estimator)
paper-printed   the paper's law as printed (it does not track)
ctc-pd          computed torque PD, poles (−8, −8)
ctc-pid         computed torque PID, poles (−8, −8, −30)
tde             time-delay estimation control (Hsia and Youcef-Toumi)
adrc            computed torque with an extended-state observer, poles (−8, −8, −60, −60)
smc-sign        classical sliding mode, sign switching
smc-sat         preset of smc-sign with the boundary layer sat(s/δ)
=============== =================================================================
"""

from __future__ import annotations

# dsmc first, so that the registry lists the default first.
from .dsmc import AdaptiveDSMC, DSMCParams, DSMCState  # isort: skip
from .registry import (CONTROLLERS, ENTRY_POINT_GROUP, ControllerRegistry, Preset, make_controller,  # isort: skip
                       register_controller, register_preset)

# Registering the same class, or an equal preset, again is a no-op: these two lines stay
# correct if dsmc.py registers its controller and preset itself.
register_controller(AdaptiveDSMC)
#: :class:`AdaptiveDSMC` with adaptation off (K̂ = I, b̂ = 0): a named parameter set.
NonAdaptiveDSMC = register_preset("dsmc-noadapt", AdaptiveDSMC, adapt=False,
                                  doc="AdaptiveDSMC with adaptation off (K̂ = I, b̂ = 0)")

from .ablations import PIDWithEstimator, PIDWithObserver  # isort: skip
from .adrc import ADRCParams, ModelADRC
from .base import Controller, ControllerParams, StepOutput, gain, gravity_batch, sat
from .baselines import ClassicalSMC, ComputedTorquePD, CTCParams, SaturatedSMC, SMCParams
from .pid import ComputedTorquePID, PIDParams
from .printed import PaperPrintedDSMC, PrintedParams
from .tde import TDEParams, TimeDelayEstimation

__all__ = [
                       "CONTROLLERS",
                       "ENTRY_POINT_GROUP",
                       "ADRCParams",
                       "AdaptiveDSMC",
                       "CTCParams",
                       "ClassicalSMC",
                       "ComputedTorquePD",
                       "ComputedTorquePID",
                       "Controller",
                       "ControllerParams",
                       "ControllerRegistry",
                       "DSMCParams",
                       "DSMCState",
                       "ModelADRC",
                       "NonAdaptiveDSMC",
                       "PIDParams",
                       "PIDWithEstimator",
                       "PIDWithObserver",
                       "PaperPrintedDSMC",
                       "Preset",
                       "PrintedParams",
                       "SMCParams",
                       "SaturatedSMC",
                       "StepOutput",
                       "TDEParams",
                       "TimeDelayEstimation",
                       "gain",
                       "gravity_batch",
                       "make_controller",
                       "register_controller",
                       "register_preset",
                       "sat",
]
