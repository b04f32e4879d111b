"""Review of the native bridge (dsmc_pin.native) and the compiled loop (dsmc_pin.compiled_loop).

What tests/test_native.py does not pin down, and the problems the review found.  The
reference of every equality is the Python path (the bridge switched off): the claim is
that the bridge and the compiled loop change no number, so each comparison is
``np.array_equal``; and each run that should take the compiled loop is checked to have
taken it (counting its calls), so an equality is never between two Python-path runs.
The findings tests (last section) failed before their fixes; the one left xfail(strict=True)
is a documented limitation.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import os
import subprocess
import sys
import textwrap

import numpy as np
import pinocchio as pin
import pytest
from reference import assert_same_result

from dsmc_pin import compiled_loop, native, simulation
from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.controllers import make_controller
from dsmc_pin.controllers.dsmc import AdaptiveDSMC
from dsmc_pin.faults import LockedJoint, LossOfEffectiveness
from dsmc_pin.references import paper_reference
from dsmc_pin.scenarios import builtin_scenario
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import simulate, simulate_batch

needs_bridge = pytest.mark.skipif(not native.AVAILABLE, reason=f"native bridge {native.STATUS}")


_same = assert_same_result


@pytest.fixture
def blocks(monkeypatch):
    """Counts the compiled loop's calls (its blocks of periods)."""
    calls = []
    original = compiled_loop.run_periods

    def counting(*args):
        calls.append(args[1] - args[0])              # periods asked for
        return original(*args)
    monkeypatch.setattr(compiled_loop, "run_periods", counting)
    return calls


def _fast_and_slow(monkeypatch, make):
    """make() with the bridge (and the compiled loop where it applies), then with the
    bridge switched off (arms built after the switch and cached handles alike)."""
    fast = make()
    with monkeypatch.context() as mp:
        mp.setattr(native, "AVAILABLE", False)
        slow = make()
    return fast, slow


def _paper(controller=lambda arm: make_controller("dsmc", arm), controller_arm=None, **kw):
    def make():
        arm = Arm.paper()
        carm = arm if controller_arm is None else controller_arm(arm)
        kw.setdefault("duration", 1.0)
        return simulate(arm, controller(carm), paper_reference(), [0.5, -0.5], **kw)
    return make


# ---------------------------------------------------------------- behaviour pinned down


@needs_bridge
def test_compiled_loop_across_many_table_blocks(monkeypatch, blocks):
    """Without a progress callback a compiled block runs to the end of the tables' block
    (about 40 000 periods on the paper arm, so no test of test_native.py crosses one):
    with a small table budget a 0.6 s run crosses 7 of them (tables rebuilt, metrics
    flushed, the noise drawn per block), with the numbers of the Python loop."""
    monkeypatch.setattr(simulation, "_TABLE_BUDGET", 1 << 11)
    make = _paper(sensors=Sensors(q_std=1e-4, v_std=1e-3, latency=1, seed=4), record_every=3,
                  faults=[LossOfEffectiveness(joint=1, onset=0.4, factor=0.5)], duration=0.6)
    fast, slow = _fast_and_slow(monkeypatch, make)
    assert len(blocks) >= 7, blocks
    _same(fast, slow)


@needs_bridge
def test_compiled_loop_with_every_stage_at_once(monkeypatch, blocks):
    """Quantised, noisy, late sensors with differentiated velocity, saturating,
    rate-limited, lagged actuators, two semi-implicit Euler steps per period, decimated
    recording, a fault and a controller model 10 % heavier than the plant (two arms,
    two pairs of handles), all in one run through the compiled loop."""
    make = _paper(controller_arm=lambda arm: arm.with_scaled_masses(1.1),
                  sensors=Sensors(q_std=1e-5, counts_per_rev=2 ** 17, velocity="differentiated",
                                  velocity_bandwidth=200.0, latency=2, seed=7),
                  actuators=Actuators(limit=[60.0, 30.0], rate_limit=3000.0, bandwidth=300.0),
                  dt=5e-4, control_dt=1e-3, integrator="euler", record_every=3,
                  faults=[LossOfEffectiveness(joint=0, onset=0.5, factor=0.6)])
    fast, slow = _fast_and_slow(monkeypatch, make)
    assert blocks and sum(blocks) >= 900
    assert (np.abs(fast.tau_cmd) > 30.0).any()          # the saturation branch ran
    _same(fast, slow)


class _OwnStep(AdaptiveDSMC):
    """A user's DSMC that overrides step (here: only to call it)."""

    name = "dsmc-own-step-review"

    def step(self, state, t, q, v, ref):
        return super().step(state, t, q, v, ref)


@needs_bridge
@pytest.mark.parametrize("which", ["dsmc-noadapt", "own-step"])
def test_preset_takes_the_compiled_loop_and_an_own_step_does_not(monkeypatch, blocks, which):
    """A preset of the DSMC (adapt=False) runs in the compiled loop; a subclass that
    overrides step keeps its step (each period through Python, the native period
    inside it); both give the Python path's numbers."""
    ctrl = (lambda arm: make_controller("dsmc-noadapt", arm)) if which == "dsmc-noadapt" else _OwnStep
    fast, slow = _fast_and_slow(monkeypatch, _paper(ctrl))
    assert bool(blocks) == (which == "dsmc-noadapt"), blocks
    _same(fast, slow)


@needs_bridge
def test_a_batch_of_two_equals_the_single_native_run():
    """A scenario alone (bridge, compiled loop) and the same scenario as the second of a
    batch of two (Pinocchio's bindings, the Python loop) give the same numbers: what
    lets a campaign's batch be checked against a single run."""
    plant, case, opts = builtin_scenario("paper-realistic").build()
    opts = dataclasses.replace(opts, duration=1.0)
    case = dataclasses.replace(case, faults=[])
    alone = simulate_batch(plant, [case], opts)[0].result
    pair = simulate_batch(plant, [case, dataclasses.replace(case)], opts)[1].result
    _same(alone, pair)


@needs_bridge
def test_diagnosis_and_accommodation_equal_the_python_path(monkeypatch, blocks):
    """With the diagnosis stage on, no compiled loop; the native DSMC period runs until
    the accommodation, then the Python step: the same numbers as without the bridge."""
    def make():
        plant, case, opts = builtin_scenario("paper-free-swing").build()
        case = dataclasses.replace(case, faults=[dataclasses.replace(f, onset=0.5) for f in case.faults])
        return simulate_batch(plant, [case], dataclasses.replace(opts, duration=0.8))[0].result
    fast, slow = _fast_and_slow(monkeypatch, make)
    assert not blocks
    assert fast.meta["metrics"]["lost_joints"] == ["joint2"]       # accommodated (joint2 passive)
    _same(fast, slow)


@needs_bridge
def test_a_model_changed_in_place_is_the_one_the_kernels_see(monkeypatch):
    """The handle is the Python model itself: a body made heavier in place after a
    first run changes the next run (not vacuous) and both paths see it alike."""
    def make(change: bool):
        def run():
            arm = Arm.paper()
            simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=0.1)
            if change:
                inertia = arm.model.inertias[2]
                arm.model.inertias[2] = pin.Inertia(inertia.mass * 1.5, inertia.lever, inertia.inertia * 1.5)
            return simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=0.5)
        return run
    fast, slow = _fast_and_slow(monkeypatch, make(True))
    _same(fast, slow)
    assert not np.array_equal(fast.q, make(False)().q)


# ---------------------------------------------------------------- the review's findings (fixed, and one limitation)


@needs_bridge
def test_the_compiled_loop_runs_until_a_later_lock(blocks):
    arm = Arm.paper()
    simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=1.0,
             faults=[LockedJoint(joint=1, onset=0.8)])
    assert sum(blocks) >= 700, blocks


@pytest.mark.xfail(strict=True, reason="documented limitation (Arm.gravity_free): the gravity-free copy is made "
                                       "once per model object, so a body changed in place afterwards is not in it "
                                       "(M(q) x, the DSMC's momentum, keeps the old masses, native or not); assign "
                                       "a changed copy to arm.model instead")
def test_gravity_free_copy_follows_an_in_place_change():
    arm = Arm.paper()
    q, x = np.array([[0.3, -0.4]]), np.array([[1.0, 2.0]])
    arm.mass_product_batch(q, x)                                  # the copy is made here
    inertia = arm.model.inertias[2]
    arm.model.inertias[2] = pin.Inertia(inertia.mass * 1.5, inertia.lever, inertia.inertia * 1.5)
    np.testing.assert_allclose(arm.mass_product_batch(q, x)[0], arm.mass_matrix(q[0]) @ x[0], rtol=1e-12)


@needs_bridge
def test_a_replaced_model_is_the_one_the_kernels_see(monkeypatch):
    def run():
        arm = Arm.paper()
        simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=0.1)
        model = pin.Model(arm.model)
        inertia = model.inertias[2]
        model.inertias[2] = pin.Inertia(inertia.mass * 1.5, inertia.lever, inertia.inertia * 1.5)
        arm.model, arm.data = model, model.createData()
        return simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=0.5)
    fast, slow = _fast_and_slow(monkeypatch, run)
    assert np.array_equal(fast.q, slow.q)


def test_a_library_without_the_symbols_falls_back(monkeypatch):
    from pathlib import Path

    libm = ctypes.util.find_library("m")
    if libm is None:
        pytest.skip("no libm to stand in for a foreign library")
    monkeypatch.delenv("DSMC_PIN_NATIVE", raising=False)
    monkeypatch.setattr(native, "_library_path", lambda: Path(libm))
    lib, status = native._load()
    assert lib is None and status.startswith("off"), status


@needs_bridge
def test_a_failing_self_check_falls_back(monkeypatch):
    class NoModel:
        """The loaded library, except that it recognises no pinocchio.Model."""

        def __init__(self, lib):
            self._lib = lib

        def __getattr__(self, name):
            return getattr(self._lib, name)

        @staticmethod
        def dsmc_pin_native_model(model):
            return None
    monkeypatch.setattr(native, "_LIB", NoModel(native._LIB))
    assert native._self_check().startswith("off")


def test_the_library_of_this_interpreter_is_chosen(monkeypatch, tmp_path):
    import importlib.machinery

    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    mine = tmp_path / f"_bridge{suffix}"
    for name in ("_bridge.cpython-30-x86_64-linux-gnu.so", mine.name):
        (tmp_path / name).write_bytes(b"")
    monkeypatch.setattr(native, "__file__", str(tmp_path / "__init__.py"))
    assert native._library_path() == mine


@pytest.mark.slow
@needs_bridge
def test_ctrl_c_in_the_compiled_loop_is_a_keyboard_interrupt(tmp_path):
    code = textwrap.dedent("""
        import os, signal, threading
        from dsmc_pin.arm import Arm
        from dsmc_pin.controllers import make_controller
        from dsmc_pin.references import paper_reference
        from dsmc_pin.simulation import simulate
        from dsmc_pin import native
        assert native.AVAILABLE, native.STATUS       # else this would not test the compiled loop
        arm = Arm.paper()
        run = lambda d: simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=d,
                                 record_every=0)
        run(0.5)                                   # kernels loaded: the interrupt lands in the long run
        threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
        try:
            run(3000.0)
            print("finished")
        except KeyboardInterrupt:
            print("KeyboardInterrupt")
        except BaseException as e:
            print(type(e).__name__)
    """)
    env = {k: v for k, v in os.environ.items() if k != "DSMC_PIN_NATIVE"}
    # cwd: not the repository, whose source tree would shadow an installed wheel (and its bridge)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=240,
                          cwd=tmp_path)
    assert proc.stdout.strip().splitlines()[-1:] == ["KeyboardInterrupt"], (proc.stdout, proc.stderr[-1500:])
