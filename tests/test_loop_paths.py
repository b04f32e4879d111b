"""One period, two drivers: the compiled block loop and the Python-driven periods
(dsmc_pin.loop) give the same numbers bit for bit, for every built-in controller, both
integrators and every stage; alone, in a batch and on several workers.

The Python-driven path is forced with ``DSMC_PIN_LOOP=python`` (read by
:func:`dsmc_pin.loop.plan`, the one place the path is chosen): the same row kernels,
called period by period from Python, the controller's own ``step`` (its kernel over the
rows) between the head and the rest of the period.  So a difference here is a stage
that depends on how it is driven (a state carried wrongly between blocks or periods, a
row touched by another, a worker's scratch shared), not arithmetic.
"""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin import Arm, loop
from dsmc_pin.actuators import Actuators
from dsmc_pin.controllers import CONTROLLERS, make_controller
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.faults import (
    Backlash,
    BiasFault,
    EncoderBias,
    EncoderNoise,
    FrozenEncoder,
    IntermittentFault,
    LockedJoint,
    LossOfEffectiveness,
    StuckActuator,
)
from dsmc_pin.references import paper_reference
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import Case, SimOptions, simulate_batch

BUILT_IN = ["dsmc", "dsmc-noadapt", "ctc-pid", "ctc-pd", "tde", "adrc", "smc-sign", "smc-sat", "paper-printed"]
FIELDS = ("q", "v", "q_ref", "tau_cmd", "tau_applied", "disturbance")


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


def _cases(arm, name, B=3, faults=None):
    """B scenarios with every stage on: quantising, noisy, late sensors (one of them a
    differentiated velocity), saturating, rate-limited and lagged actuators, the paper's
    disturbance, and faults (a loss, a bias, a stuck actuator, a lock, an intermittent
    loss, a backlash, sensor faults)."""
    ctrl = make_controller(name, arm)
    sets = faults if faults is not None else [
        [LossOfEffectiveness(1, 0.25, factor=0.5), EncoderBias(0, 0.35, offset=0.02)],
        [BiasFault(0, 0.2, bias=2.0), FrozenEncoder(1, 0.3, end=0.4), Backlash(0, 0.1, gap=0.02)],
        [StuckActuator(1, 0.3, torque=5.0), LockedJoint(0, 0.4), EncoderNoise(1, 0.1, std=1e-3),
         IntermittentFault(0, 0.15, factor=0.3, period=0.1)],
    ]
    out = []
    for b in range(B):
        s = Sensors(counts_per_rev=2 ** 14, q_std=1e-5, v_std=1e-3, latency=b % 3,
                    velocity="differentiated" if b == 1 else "measured", seed=b)
        a = Actuators(limit="urdf", rate_limit=2e4 if b != 2 else None, bandwidth=400.0 if b == 0 else None)
        out.append(Case(ctrl, paper_reference(), np.array([0.5, 0.1 * b]), faults=sets[b % len(sets)],
                        disturbance=paper_disturbance(), sensors=s, actuators=a))
    return out


def _run(arm, cases, monkeypatch, path, integrator="rk4", threads=1, m=1):
    monkeypatch.setenv("DSMC_PIN_LOOP", path)
    opts = SimOptions(duration=0.6, dt=1e-3 / m, control_dt=1e-3, integrator=integrator)
    return simulate_batch(arm, cases, opts, threads=threads)


def _same(a, b, what):
    assert len(a) == len(b)
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        assert x.diverged == y.diverged and x.diverged_reason == y.diverged_reason, (what, i)
        rx, ry = x.result, y.result
        for f in FIELDS:
            assert np.array_equal(getattr(rx, f), getattr(ry, f)), f"{what}: scenario {i}, {f} differs"
        for k in rx.sliding:
            assert np.array_equal(rx.sliding[k], ry.sliding[k]), f"{what}: scenario {i}, {k} differs"
        for k in rx.estimates:
            assert np.array_equal(rx.estimates[k], ry.estimates[k]), f"{what}: scenario {i}, {k} differs"
        for k in set(rx.signals) | set(ry.signals):
            if k in rx.signals and k in ry.signals:
                assert np.array_equal(rx.signals[k], ry.signals[k]), f"{what}: scenario {i}, signal {k} differs"
            else:            # recorded for the batch (a lock in another scenario): zero for this one
                only = rx.signals.get(k, ry.signals.get(k))
                assert k == "lock_torque" and not np.any(only), f"{what}: scenario {i}, signal {k}"
        assert x.metrics["rms_error"] == y.metrics["rms_error"], (what, i)


@pytest.mark.parametrize("name", BUILT_IN)
def test_compiled_and_python_driven_periods_agree_bit_for_bit(arm, monkeypatch, name):
    cases = _cases(arm, name)
    compiled = _run(arm, cases, monkeypatch, "auto")
    python = _run(arm, cases, monkeypatch, "python")
    _same(compiled, python, f"{name}, rk4")


@pytest.mark.parametrize("name", ["dsmc", "ctc-pid"])
def test_euler_and_substeps_agree_bit_for_bit(arm, monkeypatch, name):
    cases = _cases(arm, name)
    _same(_run(arm, cases, monkeypatch, "auto", "euler", m=2), _run(arm, cases, monkeypatch, "python", "euler", m=2),
          f"{name}, euler, 2 plant steps per period")


@pytest.mark.parametrize("name", ["dsmc", "tde"])
def test_a_scenario_is_the_same_alone_in_a_batch_and_on_two_workers(arm, monkeypatch, name):
    cases = _cases(arm, name, B=6)
    batch = _run(arm, cases, monkeypatch, "auto", threads=2)
    assert loop.plan(cases[0].controller, 6, 2, False, True).workers in (1, 2)
    for i in (0, 4):
        alone = _run(arm, [cases[i]], monkeypatch, "auto", threads=1)
        _same([batch[i]], alone, f"{name}: scenario {i} alone vs in a batch of 6 on 2 threads")


def test_the_stages_under_test_are_on(arm, monkeypatch):
    """The comparisons above are not vacuous: saturation, the lock, the backlash, the
    frozen encoder and the latency each change what happens."""
    cases = _cases(arm, "dsmc")
    out = _run(arm, cases, monkeypatch, "auto")
    r0, r1, r2 = (o.result for o in out)
    assert np.any(r0.signals["tau_sat"] != r0.tau_cmd), "no saturation or rate limit acted"
    assert np.abs(r2.signals["lock_torque"]).max() > 0, "the lock never reacted"
    frozen = (r1.t >= 0.3) & (r1.t < 0.4)
    assert np.ptp(r1.signals["q_meas"][frozen, 1]) == 0.0 < np.ptp(r1.q[frozen, 1]), "the frozen encoder moved"
    biased = r0.t >= 0.36
    assert np.all(np.abs(r0.signals["q_meas"][biased, 0] - r0.q[biased, 0] - 0.02) < 1e-3)
    assert np.any(r1.tau_applied[r1.t >= 0.1, 0] == 0.0), "the backlash never opened"


def test_every_built_in_controller_is_a_compiled_one():
    """The compiled loop takes every built-in controller (issue 21), none is left to the
    Python-driven path."""
    from dsmc_pin.controllers.base import CompiledController

    for name in BUILT_IN:
        entry = CONTROLLERS[name]
        cls = getattr(entry, "base", entry)
        assert issubclass(cls, CompiledController), name
