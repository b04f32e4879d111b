"""The ablation presets (dsmc_pin/controllers/ablations.py): what they are, and that
``ctc-pid+obs`` is ``ctc-pid``'s loop.

With exact sensors the kinematic observer is off, so ``ctc-pid+obs`` (the DSMC with
rho2 = 0, adapt = false) and ``ctc-pid`` are two discretisations of the same
continuous-time PID (poles −8, −8, −30): the DSMC integrates e_k into its integral
before using it, ``ctc-pid`` after.  Their trajectories then differ by O(T) (measured on
the paper's arm, its reference and disturbance, 3 s: 8.8e-4 rad at T = 1 ms, 4.4e-4 at
0.5 ms, 2.2e-4 at 0.25 ms), and the Richardson combination 2 d(T/2) − d(T) of the
difference d removes that term: 3.7e-7 rad at T = 1 ms, 9.3e-8 at 0.5 ms (O(T²)).
A loop that differs in continuous time keeps a difference there: measured 1.3e-4 rad
for dsmc-noadapt (rho2 = 2), 3.5e-5 for rho2 = 0.5, 6.9e-5 for rho1 = 31 instead of 30,
1.7e-3 for λ = 8.1, 2.3e-3 for ctc-pid+est (the estimator on).
"""

import numpy as np
import pytest

from dsmc_pin.controllers import CONTROLLERS, AdaptiveDSMC, make_controller
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.references import paper_reference
from dsmc_pin.simulation import simulate

Q0 = [0.5, 0.0]
#: The bound on the Richardson-extrapolated difference, rad: 8× the measured 3.7e-7,
#: 10× below the smallest continuous-time change measured (rho2 = 0.5: 3.5e-5).
RICHARDSON_BOUND = 3e-6


def _q(arm, name, dt, **gains):
    ctrl = make_controller(name, arm, **gains)
    r = simulate(arm, ctrl, paper_reference(), Q0, disturbance=paper_disturbance(), duration=3.0, dt=dt)
    return r.t, r.q


def _difference(arm, name, dt, **gains):
    t, q = _q(arm, name, dt, **gains)
    t0, q0 = _q(arm, "ctc-pid", dt)
    assert np.array_equal(t, t0)
    return t, q - q0


def _richardson(arm, name, T, **gains):
    """max |2 d(T/2) − d(T)| over the run, d = q(name) − q(ctc-pid), and max |d(T)|."""
    t1, d1 = _difference(arm, name, T, **gains)
    t2, d2 = _difference(arm, name, T / 2, **gains)
    assert np.allclose(t2[::2], t1)
    return float(np.abs(2.0 * d2[::2] - d1).max()), float(np.abs(d1).max())


def test_presets_are_registered_and_named(paper_arm):
    for name, rho2, adapt in (("ctc-pid+obs", 0.0, False), ("ctc-pid+est", 0.0, True)):
        preset = CONTROLLERS[name]
        assert preset.base is AdaptiveDSMC
        ctrl = make_controller(name, paper_arm)
        assert np.all(np.asarray(ctrl.params.rho2) == rho2) and ctrl.params.adapt is adapt
        assert ctrl.describe()["name"] == name
        # every other gain is the DSMC's default: the same poles −8, −8, −30
        for key, want in (("lam_e", 8.0), ("lam_s", 8.0), ("rho1", 30.0), ("delta", 1.0)):
            assert np.all(np.asarray(getattr(ctrl.params, key)) == want), key
        assert set(preset.defaults) == {"rho2", "adapt"}
    # the DSMC with its own defaults is still called dsmc, without adaptation dsmc-noadapt
    assert make_controller("dsmc", paper_arm, rho2=2.0).describe()["name"] == "dsmc"
    assert make_controller("dsmc", paper_arm, adapt=False).describe()["name"] == "dsmc-noadapt"


def test_pid_with_observer_is_ctc_pid_with_exact_sensors(paper_arm):
    rich, d = _richardson(paper_arm, "ctc-pid+obs", 1e-3)
    assert d <= 1e-3, d                      # measured 8.8e-4 rad: an O(T) discretisation difference
    assert rich <= RICHARDSON_BOUND, rich    # measured 3.7e-7 rad
    rich_half, _ = _richardson(paper_arm, "ctc-pid+obs", 5e-4)
    assert rich_half <= 0.4 * rich, (rich_half, rich)   # O(T²): measured ratio 0.25


@pytest.mark.parametrize("name, gains", [("dsmc-noadapt", {}), ("ctc-pid+obs", {"rho2": 0.5}),
                                         ("ctc-pid+obs", {"rho1": 31.0}), ("ctc-pid+est", {})])
def test_the_comparison_sees_a_different_loop(paper_arm, name, gains):
    """The bound above fails for a loop that is not ctc-pid's: the sliding term on, other
    poles, or the estimator on."""
    rich, _ = _richardson(paper_arm, name, 1e-3, **gains)
    assert rich > 10 * RICHARDSON_BOUND, (name, gains, rich)
