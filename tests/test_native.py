"""The native bridge (dsmc_pin.native): Pinocchio's ABA and RNEA called from kernels.

References: Pinocchio's own Python bindings (pin.aba, pin.rnea), which run the same
compiled algorithms, so the bridge must agree with them exactly; and the closed loop
through the Python path (the bridge switched off), which must give the same
trajectory bit for bit.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest
from reference import assert_same_result

from dsmc_pin import native
from dsmc_pin.arm import Arm
from dsmc_pin.scenarios import builtin_scenario
from dsmc_pin.simulation import simulate_batch

needs_bridge = pytest.mark.skipif(not native.AVAILABLE, reason=f"native bridge {native.STATUS}")


def test_bridge_is_on_where_it_was_built():
    """CI installs with a compiler: there the bridge must be built and on (a silent
    fallback would hide a broken build); elsewhere, if built, it must be on unless
    switched off."""
    built = native._library_path() is not None
    if os.environ.get("CI", "").lower() == "true":
        assert built, "CI: the native bridge was not built by pip install"
    if built and os.environ.get("DSMC_PIN_NATIVE", "1") != "0":
        assert native.AVAILABLE, native.STATUS
    assert (native.STATUS == "on") == native.AVAILABLE


@needs_bridge
@pytest.mark.parametrize("model_name", ["paper", "sample", "ur5"])
def test_aba_rnea_equal_pinocchio_bindings(model_name):
    if model_name == "paper":
        model = Arm.paper().model
    elif model_name == "sample":
        model = pin.buildSampleModelManipulator()
    else:
        model = Arm.from_example_robot_data("ur5").model
    h = native.handle(model)
    assert h is not None
    data = model.createData()
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = pin.randomConfiguration(model, -np.pi * np.ones(model.nq), np.pi * np.ones(model.nq))
        v, x = rng.normal(scale=3.0, size=(2, model.nv))
        assert np.array_equal(h.aba(q, v, x), pin.aba(model, data, q, v, x, pin.Convention.WORLD))
        assert np.array_equal(h.rnea(q, v, x), pin.rnea(model, data, q, v, x))


@needs_bridge
def test_handle_follows_the_model_and_checks_shapes():
    """The handle reads the Python model itself (a changed gravity is seen), and its
    Python-side calls refuse a wrong shape instead of reading past an array."""
    model = pin.Model(Arm.paper().model)
    h = native.handle(model)
    q, v, a = np.array([0.3, -0.2]), np.zeros(2), np.zeros(2)
    before = h.rnea(q, v, a)
    model.gravity = pin.Motion.Zero()
    assert np.abs(before).max() > 1.0
    assert np.array_equal(h.rnea(q, v, a), np.zeros(2))
    with pytest.raises(ValueError, match="expected shapes"):
        h.aba(np.zeros(3), v, a)
    with pytest.raises(TypeError, match="not a pinocchio.Model"):
        native.handle(object())


def _run(scenario: str, duration: float, **changes):
    plant, case, opts = builtin_scenario(scenario, **changes).build()
    opts = dataclasses.replace(opts, duration=duration)
    out = simulate_batch(plant, [dataclasses.replace(case, faults=[f for f in case.faults
                                                                  if f.onset < duration])], opts)[0]
    return out.result


def _python_path(monkeypatch):
    """Switch the bridge off for arms built from now on and for cached handles."""
    monkeypatch.setattr(native, "AVAILABLE", False)


@needs_bridge
@pytest.mark.parametrize("scenario", ["paper-fault", "paper-realistic"])
@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_closed_loop_equals_python_path(monkeypatch, scenario, integrator):
    """The DSMC period and the plant step through the bridge give the trajectory, the
    controller's state and the metrics of the Python path, bit for bit (paper-realistic:
    noisy quantised sensors, latency, torque limits, so the latency and saturation
    branches of the native period run too)."""
    fast = _run(scenario, 6.0, integrator=integrator)
    _python_path(monkeypatch)
    slow = _run(scenario, 6.0, integrator=integrator)
    assert np.array_equal(fast.q, slow.q) and np.array_equal(fast.v, slow.v)
    assert np.array_equal(fast.tau_cmd, slow.tau_cmd)
    for key in ("k_hat", "d_hat", "k_var"):
        assert np.array_equal(fast.estimates[key], slow.estimates[key]), key
    for key in ("sigma", "z", "residual"):
        assert np.array_equal(fast.sliding[key], slow.sliding[key]), key
    assert fast.metrics["rms_error"] == slow.metrics["rms_error"]


@needs_bridge
def test_native_period_saturates_and_compensates_latency(monkeypatch):
    """A run that saturates (the observer's M⁻¹ correction) with two periods of latency
    (the law at the observer's state) is one of the cases above; check that it really
    exercises both branches, so the equality test is not vacuous."""
    res = _run("paper-realistic", 6.0)
    limit = np.asarray(res.meta["actuators"]["limit"], dtype=float)
    assert res.meta["sensors"]["latency"] >= 1
    assert (np.abs(res.tau_cmd) > limit).any()


@pytest.mark.slow
@needs_bridge
def test_bridge_switch_in_a_fresh_process(tmp_path):
    """DSMC_PIN_NATIVE=0 turns the bridge off (STATUS says so), and a run there equals
    the run with the bridge on in this process."""
    code = ("import numpy as np, dataclasses; from dsmc_pin import native; "
            "from dsmc_pin.scenarios import builtin_scenario; from dsmc_pin.simulation import simulate_batch; "
            "p, c, o = builtin_scenario('paper-fault').build(); o = dataclasses.replace(o, duration=1.0); "
            "r = simulate_batch(p, [dataclasses.replace(c, faults=[])], o)[0].result; "
            "print(native.STATUS); print(repr(r.q[-1].tolist()))")
    env = {**os.environ, "DSMC_PIN_NATIVE": "0"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300,
                          cwd=tmp_path)     # not the repository (its source tree would shadow the installed wheel)
    assert proc.returncode == 0, proc.stderr[-2000:]
    status, last = proc.stdout.strip().splitlines()[-2:]
    assert status == "off: DSMC_PIN_NATIVE=0"
    plant, case, opts = builtin_scenario("paper-fault").build()
    here = simulate_batch(plant, [dataclasses.replace(case, faults=[])], dataclasses.replace(opts, duration=1.0))
    assert eval(last) == here[0].result.q[-1].tolist()


def test_python_path_without_bridge_runs(monkeypatch):
    """With the bridge off, single runs take Pinocchio's bindings and still work (the
    path a machine without a compiler gets)."""
    _python_path(monkeypatch)
    arm = Arm.paper()
    assert arm.native_handles() is None
    res = _run("paper-fault", 0.5)
    assert np.isfinite(res.q).all() and res.q.shape == (500, 2)



@needs_bridge
def test_single_runs_take_the_bridge(monkeypatch):
    """The equality tests above compare two different paths: one scenario of the paper
    arm takes the bridge in the plant and the DSMC, a batch or the switched-off bridge
    does not."""
    from dsmc_pin.plant import Plant

    plant, case, _ = builtin_scenario("paper-fault").build()
    q0 = np.zeros((1, 2))
    assert Plant(plant, "rk4", 1e-3, 1).native is not None
    assert Plant(plant, "rk4", 1e-3, 4).native is None
    assert case.controller.initial_state(q0, q0, 1e-3).c.native is not None
    assert case.controller.initial_state(np.zeros((3, 2)), np.zeros((3, 2)), 1e-3).c.native is None
    _python_path(monkeypatch)
    assert Plant(plant, "rk4", 1e-3, 1).native is None
    assert case.controller.initial_state(q0, q0, 1e-3).c.native is None


_same = assert_same_result


def _both(monkeypatch, **kw):
    """The same run with the bridge (and the compiled loop) and without."""
    from dsmc_pin.controllers import make_controller
    from dsmc_pin.references import paper_reference
    from dsmc_pin.simulation import simulate

    def run():
        arm = Arm.paper()
        calls = []
        res = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5],
                       progress=lambda k, N: calls.append((k, N)), **kw)
        return res, calls
    fast = run()
    with monkeypatch.context() as mp:
        _python_path(mp)
        slow = run()
    return fast, slow


@needs_bridge
@pytest.mark.parametrize("case", ["record_every_7", "no_record", "substeps", "actuators", "lock_later",
                                  "diverges"])
def test_compiled_loop_equals_python_loop(monkeypatch, case):
    """The compiled loop (dsmc_pin.compiled_loop) against the simulator's own loop:
    decimated recording and metrics from the buffer, nothing recorded, two plant steps
    per control period, saturating, rate-limited, lagged actuators with a fault, a lock
    that starts later (the compiled loop runs up to it, the Python loop from then on),
    and a run that diverges inside a block (the same time, reason and last sample); and
    the progress reports."""
    from dsmc_pin.actuators import Actuators
    from dsmc_pin.faults import LockedJoint, LossOfEffectiveness

    kw: dict = {"duration": 2.5, "faults": [LossOfEffectiveness(joint=1, onset=1.0, factor=0.4)]}
    if case == "record_every_7":
        kw["record_every"] = 7
    elif case == "no_record":
        kw["record_every"] = 0
    elif case == "substeps":
        kw.update(dt=5e-4, control_dt=1e-3, integrator="euler")
    elif case == "actuators":
        kw["actuators"] = Actuators(limit=[20.0, 10.0], rate_limit=2000.0, bandwidth=300.0)
    elif case == "lock_later":
        kw["faults"] = [LockedJoint(joint=1, onset=1.5)]
    elif case == "diverges":
        kw["q_max"] = 0.95          # |q1| reaches 1.0 rad at about 1 s
    (fast, fast_calls), (slow, slow_calls) = _both(monkeypatch, **kw)
    assert fast_calls == slow_calls and fast_calls[-1] == (2500, 2500)
    assert len(fast_calls) == (1 if case == "diverges" else 3)
    if case == "no_record":
        assert fast.q.shape[0] == 0
    if case == "diverges":
        assert fast.meta["diverged"] and 0.5 < fast.meta["diverged_time"] < 2.0, fast.meta["diverged_time"]
    _same(fast, slow)


@needs_bridge
def test_threads_get_their_own_pinocchio_data():
    """The compiled kernels release the GIL: two runs of one arm in two threads must
    each have their own Data (and give the numbers of a run alone)."""
    import threading

    from dsmc_pin.controllers import make_controller
    from dsmc_pin.references import paper_reference
    from dsmc_pin.simulation import simulate

    arm = Arm.paper()
    here = arm.native_handles()
    seen = {}

    def handles():
        seen[threading.get_ident()] = arm.native_handles()
    t = threading.Thread(target=handles)
    t.start()
    t.join()
    other = next(iter(seen.values()))
    assert other[0].data != here[0].data and other[1].data != here[1].data
    assert arm.native_handles() is here

    def run(out, i):
        out[i] = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=3.0).q
    out: dict = {}
    threads = [threading.Thread(target=run, args=(out, i)) for i in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    alone = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=3.0).q
    for i in range(3):
        assert np.array_equal(out[i], alone)
