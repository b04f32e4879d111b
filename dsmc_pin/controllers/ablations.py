"""The ablation presets of issue 20 §4: the corrected DSMC with layers taken away.

Inside its boundary layer :class:`~dsmc_pin.controllers.dsmc.AdaptiveDSMC` is a
computed-torque PID with poles −Λ, −λ, −ρ1 (−8, −8, −30 by default, those of
``ctc-pid``) plus three layers:

(a) the kinematic observer on the measurements (a steady-state Kalman filter on q, q̇
    driven by the commanded acceleration, told the sensors' datasheet noise and
    latency; it is off with exact sensors, where there is nothing to filter);
(b) the estimator of k̂ and b̂ (the generalized-momentum residual and the Kalman filter
    on y = k u + b, feeding K̂⁻¹ and b̂ into the inner loop), ``adapt``;
(c) the sliding-mode term ρ2 sat(σ/δ) of the reaching law, ``rho2``.

With ρ2 = 0 the reaching law is σ̇ = −ρ1 σ, so the integral form's I = ∫ρ1λΛ e dt and
the law is exactly u = K̂⁻¹ [M(q)(q̈_d − 46 ė − 544 e − 1920 ∫e + ...) + h − b̂], the
PID of ``ctc-pid`` on the observer's state with the estimator (the bumpless start
z(0) = 0 and the anti-windup |z| <= z_max, both ``ctc-pid``'s too).  So the chain of
presets, each adding one layer:

=============== ============================================================== =========
name            what                                                           layers
=============== ============================================================== =========
ctc-pid         :class:`~dsmc_pin.controllers.pid.ComputedTorquePID`           none
ctc-pid+obs     AdaptiveDSMC, rho2 = 0, adapt = False                          (a)
ctc-pid+est     AdaptiveDSMC, rho2 = 0, adapt = True                           (a), (b)
dsmc            AdaptiveDSMC (rho2 = 2 rad/s³, δ = 1 rad/s²)                   (a)-(c)
dsmc-noadapt    AdaptiveDSMC, adapt = False                                    (a), (c)
=============== ============================================================== =========

and the diagnosis and accommodation (``[diagnosis] enabled = true, accommodate =
true``) may be added to any of the AdaptiveDSMC presets (they accommodate; ``ctc-pid``
does not).  Every other setting (the estimator's, the observer's, z_max, the poles)
is the DSMC's default, so a difference between two neighbours of the chain is the one
layer.  ``tests/test_ablations.py`` checks that ``ctc-pid+obs`` tracks like
``ctc-pid`` with exact sensors and ``scripts/ablation.py`` prints what each layer buys
on ``campaigns/ablation.toml``.
"""

from __future__ import annotations

from .dsmc import AdaptiveDSMC
from .registry import register_preset

__all__ = ["PIDWithEstimator", "PIDWithObserver"]

#: ``ctc-pid+obs``: ``ctc-pid``'s loop plus only the kinematic observer.
PIDWithObserver = register_preset(
    "ctc-pid+obs", AdaptiveDSMC, rho2=0.0, adapt=False,
    doc="ablation: the DSMC without its sliding-mode term (rho2 = 0) nor the estimator (adapt = false): "
        "ctc-pid's PID, poles (−8, −8, −30), on the kinematic observer's state")

#: ``ctc-pid+est``: ``ctc-pid``'s loop plus the observer and the k̂/b̂ estimator.
PIDWithEstimator = register_preset(
    "ctc-pid+est", AdaptiveDSMC, rho2=0.0, adapt=True,
    doc="ablation: the DSMC without its sliding-mode term (rho2 = 0): ctc-pid's PID, poles (−8, −8, −30), "
        "on the kinematic observer's state, plus the momentum-residual k̂/b̂ estimator")
