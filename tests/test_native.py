"""The native bridge (dsmc_pin.native): Pinocchio called from inside the compiled kernels.

References: Pinocchio's own Python bindings, which run the same compiled algorithms, so
the bridge must agree with them exactly; and the same runs without the bridge
(``DSMC_PIN_NATIVE=0``, a fresh process: the kernels then call the bindings through
Python stand-ins registered under the bridge's symbols), which must give the same
numbers bit for bit.  The loading logic (a foreign library, a failing self-check, the
interpreter's own build) falls back with a reason instead of failing the import.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from dsmc_pin import native
from dsmc_pin.arm import Arm
from dsmc_pin.controllers import make_controller
from dsmc_pin.references import paper_reference
from dsmc_pin.simulation import simulate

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
@pytest.mark.parametrize("model_name", ["paper", "sample", "ur5", "free-flyer"])
def test_every_bridge_function_equals_pinocchio_bindings(model_name):
    if model_name == "paper":
        model = Arm.paper().model
    elif model_name == "sample":
        model = pin.buildSampleModelManipulator()
    elif model_name == "ur5":
        model = Arm.from_example_robot_data("ur5").model
    else:
        model = Arm.paper(base="free-floating", base_mass=50.0, base_inertia=[8.0] * 3).model
    h = native.handle(model)
    data = model.createData()
    rng = np.random.default_rng(1)
    for _ in range(30):
        q = pin.randomConfiguration(model, -np.pi * np.ones(model.nq), np.pi * np.ones(model.nq))
        v, x = rng.normal(scale=3.0, size=(2, model.nv))
        assert np.array_equal(h.aba(q, v, x), pin.aba(model, data, q, v, x, pin.Convention.WORLD))
        assert np.array_equal(h.rnea(q, v, x), pin.rnea(model, data, q, v, x))
        M = np.array(pin.crba(model, data, q))
        assert np.array_equal(h.crba(q), np.triu(M) + np.triu(M, 1).T)
        assert np.array_equal(h.integrate(q, v), pin.integrate(model, q, v))
        assert np.array_equal(h.dintegrate(q, v), pin.dIntegrate(model, q, v, pin.ARG1))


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


#: Runs written to an .npz by a child process, with and without the bridge.
_CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    from dsmc_pin import Arm, native
    from dsmc_pin.actuators import Actuators
    from dsmc_pin.controllers import make_controller
    from dsmc_pin.diagnosis import DiagnosisParams
    from dsmc_pin.faults import LockedJoint, LossOfEffectiveness
    from dsmc_pin.friction import JointFriction
    from dsmc_pin.references import paper_reference
    from dsmc_pin.sensors import Sensors
    from dsmc_pin.simulation import Case, SimOptions, simulate, simulate_batch
    print(native.STATUS)
    out = {}
    real = dict(sensors=Sensors(counts_per_rev=2**17, q_std=1e-5, velocity="differentiated", latency=1, seed=3),
                actuators=Actuators(limit="urdf"))
    arm = Arm.paper()
    runs = {
        "dsmc": lambda: simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0], duration=1.5,
                                 faults=[LossOfEffectiveness(1, 0.8, factor=0.5)], **real),
        "dsmc-euler-diag": lambda: simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0],
                                            duration=1.5, integrator="euler", diagnosis=DiagnosisParams(),
                                            faults=[LossOfEffectiveness(1, 0.8, factor=0.0)], **real),
        "tde-friction-lock": lambda: simulate(
            arm.with_friction(JointFriction([0.4, 0.2], [0.5, 0.3])), make_controller("tde", arm), paper_reference(),
            [0.5, 0.0], duration=1.0, faults=[LockedJoint(0, 0.5)]),
    }
    space = Arm.paper(base="free-floating", base_mass=50.0, base_inertia=[50 / 6] * 3, gravity=[0, 0, 0])
    runs["space"] = lambda: simulate(space, make_controller("dsmc", space), paper_reference(), [0.5, 0.0],
                                     duration=0.5, **real)
    for name, run in runs.items():
        r = run()
        for k in ("q", "v", "tau_cmd", "tau_applied"):
            out[f"{name}.{k}"] = getattr(r, k)
        for k, v in r.estimates.items():
            out[f"{name}.est.{k}"] = v
    np.savez(sys.argv[1], **out)
""")


def _child(tmp_path: Path, native_on: bool) -> tuple[str, dict]:
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    out = tmp_path / f"runs_{int(native_on)}.npz"
    env = {k: v for k, v in os.environ.items() if k != "DSMC_PIN_NATIVE"}
    if not native_on:
        env["DSMC_PIN_NATIVE"] = "0"
    # cwd: not the repository, whose source tree would shadow an installed wheel (and its bridge)
    proc = subprocess.run([sys.executable, str(script), str(out)], capture_output=True, text=True, env=env,
                          timeout=1800, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout.strip().splitlines()[-1], dict(np.load(out))


@pytest.mark.slow
@needs_bridge
def test_the_same_runs_without_the_bridge_give_the_same_numbers(tmp_path):
    """DSMC_PIN_NATIVE=0 turns the bridge off (STATUS says why) and the kernels reach
    Pinocchio through Python instead; the DSMC (RK4 and Euler, sensors, limits,
    latency, the diagnosis and its accommodation of a free swing), TDE on an arm with
    friction and a lock, and the DSMC on a free-floating base give the same numbers."""
    on_status, on = _child(tmp_path, True)
    off_status, off = _child(tmp_path, False)
    assert on_status == "on" and off_status == "off: DSMC_PIN_NATIVE=0"
    assert set(on) == set(off) and len(on) >= 16
    for k in on:
        assert np.array_equal(on[k], off[k]), k


def test_a_replaced_model_is_the_one_the_kernels_see():
    """Each run takes the arm's model as it is then (the kernels' handles are made per
    run): a model assigned to arm.model moves the next run as that model does."""
    arm = Arm.paper()
    simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=0.1)
    model = pin.Model(arm.model)
    inertia = model.inertias[2]
    model.inertias[2] = pin.Inertia(inertia.mass * 1.5, inertia.lever, inertia.inertia * 1.5)
    arm.model, arm.data = model, model.createData()
    heavy = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, -0.5], duration=0.5)
    fresh = Arm.paper()
    fresh.model, fresh.data = pin.Model(model), model.createData()
    same = simulate(fresh, make_controller("dsmc", fresh), paper_reference(), [0.5, -0.5], duration=0.5)
    light = simulate(Arm.paper(), make_controller("dsmc", Arm.paper()), paper_reference(), [0.5, -0.5], duration=0.5)
    assert np.array_equal(heavy.q, same.q) and not np.array_equal(heavy.q, light.q)


@pytest.mark.xfail(strict=True, reason="documented limitation (Arm.gravity_free): the gravity-free copy is made "
                                       "once per model object, so a body changed in place afterwards is not in it "
                                       "(M(q) x, the DSMC's momentum, keeps the old masses); assign a changed copy "
                                       "to arm.model instead")
def test_gravity_free_copy_follows_an_in_place_change():
    arm = Arm.paper()
    q, x = np.array([[0.3, -0.4]]), np.array([[1.0, 2.0]])
    arm.mass_product_batch(q, x)                                  # the copy is made here
    inertia = arm.model.inertias[2]
    arm.model.inertias[2] = pin.Inertia(inertia.mass * 1.5, inertia.lever, inertia.inertia * 1.5)
    np.testing.assert_allclose(arm.mass_product_batch(q, x)[0], arm.mass_matrix(q[0]) @ x[0], rtol=1e-12)


def test_a_library_without_the_symbols_falls_back(monkeypatch):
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


def test_runs_in_threads_get_their_own_pinocchio_data():
    """Three runs of one arm at once in three Python threads (the kernels release the
    GIL) give what each gives alone: every run makes its own Pinocchio data."""
    from concurrent.futures import ThreadPoolExecutor

    arm = Arm.paper()

    def run(q1):
        return simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, q1], duration=1.0).q
    alone = [run(q1) for q1 in (0.0, 0.2, -0.3)]
    with ThreadPoolExecutor(3) as pool:
        together = list(pool.map(run, (0.0, 0.2, -0.3)))
    for a, b in zip(alone, together, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.slow
def test_ctrl_c_in_the_compiled_loop_is_a_keyboard_interrupt(tmp_path):
    code = textwrap.dedent("""
        import os, signal, threading
        from dsmc_pin.arm import Arm
        from dsmc_pin.controllers import make_controller
        from dsmc_pin.references import paper_reference
        from dsmc_pin.simulation import simulate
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
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.stdout.strip().splitlines()[-1:] == ["KeyboardInterrupt"], (proc.stdout, proc.stderr[-1500:])
