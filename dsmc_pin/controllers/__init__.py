"""Controllers: the paper's law as printed, the corrected adaptive DSMC, and baselines.

``make_controller(name, arm, **gains)`` builds one by name; :data:`CONTROLLERS` lists them.
"""

from __future__ import annotations

from ..errors import UnknownNameError
from .base import Controller, ControllerParams, StepOutput, sat
from .baselines import ClassicalSMC, ComputedTorquePD, CTCParams, SaturatedSMC, SMCParams
from .dsmc import AdaptiveDSMC, DSMCParams, DSMCState, NonAdaptiveDSMC
from .printed import PaperPrintedDSMC, PrintedParams

#: Controller classes by name; "dsmc" is the default.
CONTROLLERS: dict[str, type[Controller]] = {
    c.name: c for c in (AdaptiveDSMC, NonAdaptiveDSMC, PaperPrintedDSMC, ComputedTorquePD, ClassicalSMC, SaturatedSMC)
}


def make_controller(name: str, arm, **gains) -> Controller:
    """Build the controller ``name`` for ``arm`` with gains overriding its defaults."""
    if name not in CONTROLLERS:
        raise UnknownNameError(f"unknown controller {name!r}; valid controllers: {sorted(CONTROLLERS)}")
    cls = CONTROLLERS[name]
    return cls(arm, cls.Params.from_dict(gains) if gains else None)


__all__ = ["CONTROLLERS", "make_controller", "Controller", "ControllerParams", "StepOutput", "sat",
           "AdaptiveDSMC", "NonAdaptiveDSMC", "DSMCParams", "DSMCState", "PaperPrintedDSMC", "PrintedParams",
           "ComputedTorquePD", "CTCParams", "ClassicalSMC", "SaturatedSMC", "SMCParams"]
