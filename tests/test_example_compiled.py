"""examples/compiled_controller.py: a user's compiled controller (a ``@kernel`` from
dsmc_pin.jit inside a registered Controller) runs as the user runs it, tracks within the
bound its law implies, and computes the same torque as the law written in plain numpy.
"""

from __future__ import annotations

import importlib
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from dsmc_pin import Arm
from dsmc_pin.controllers import CONTROLLERS, make_controller
from dsmc_pin.references import paper_reference

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "compiled_controller.py"
DT, A_DIST = 1e-3, 0.5          # the run's step (s) and the paper disturbance's amplitude (N·m)


@pytest.fixture(scope="module")
def example():
    """The example imported by its module name, as the script itself runs it (numba's cache
    ties a kernel to its module's name); registers "compiled-ctc-pd", unregistered after."""
    sys.path.insert(0, str(EXAMPLE.parent))
    try:
        yield importlib.import_module("compiled_controller")
    finally:
        sys.path.remove(str(EXAMPLE.parent))
        sys.modules.pop("compiled_controller", None)
        CONTROLLERS.unregister("compiled-ctc-pd")


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


def max_inverse_inertia(arm: Arm) -> float:
    """max over configurations of ||M(q)⁻¹||₂ (M depends on q2 only), 1/(kg·m²)."""
    return max(np.linalg.norm(np.linalg.inv(arm.mass_matrix([0.0, q2])), 2)
               for q2 in np.linspace(-math.pi, math.pi, 721))


def max_reference_torque_rate(arm: Arm, duration: float) -> float:
    """max |du/dt| (N·m/s) of the torque that holds the arm on the reference,
    u_ref = RNEA(q_d, q̇_d, q̈_d), by finite differences over the run."""
    ref = paper_reference()
    t = np.arange(0.0, duration, DT)
    u = np.array([pin.rnea(arm.model, arm.data, *(np.asarray(x, dtype=float) for x in ref.sample(tk)))
                  for tk in t])
    return float(np.abs(np.diff(u, axis=0)).max() / DT)


@pytest.mark.slow
def test_example_runs_and_tracks_within_its_bound(arm):
    """With an exact model, computed torque leaves ë + K_d ė + K_p e = W, W = M⁻¹ δ the
    torque the law did not cancel: the disturbance u_d (|u_d| <= A per joint) and the
    hold of u over each 1 ms step (|u(t) − u(t_k)| <= |u̇| dt).  1/(s + 20)² has a
    non-negative impulse response t e^{−20t} of integral 1/K_p, so
    |e| <= max||M⁻¹|| · √n · (A + |u̇| dt) / K_p.  Over the last second only W of the
    last ~1.5 s counts (the response to earlier W, and the initial error's transient
    (e0 + (ė0 + 20 e0) t) e^{−20t}, are below 1e-10 rad after 1.5 s), when the arm
    tracks and u̇ is the rate of the reference torque RNEA(q_d, q̇_d, q̈_d).
    (Measured over the last second: 3.2e-3 rad; bound 1.04e-2.)"""
    duration = 4.0
    proc = subprocess.run([sys.executable, str(EXAMPLE), "--duration", str(duration)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = re.search(r"final \|e\| = (\S+) rad, max \|e\| over the last second = (\S+) rad, diverged = (\w+)",
                  proc.stdout)
    assert m, proc.stdout
    final, last, diverged = float(m.group(1)), float(m.group(2)), m.group(3)
    assert diverged == "False"
    kp = 400.0                                           # the example's default K_p, 1/s²
    bound = max_inverse_inertia(arm) * math.sqrt(2) * (A_DIST + max_reference_torque_rate(arm, duration) * DT) / kp
    assert math.isfinite(final) and final <= last <= bound, (final, last, bound)


def test_compiled_torque_equals_the_numpy_law(example, arm):
    """The kernel's torque and error against u = RNEA(q, q̇, q̈_d − K_d ė − K_p e) in
    plain numpy with pin.rnea per scenario, on a batch with per-scenario, per-joint
    gains, to 1e-12 (the same IEEE operations; no fastmath)."""
    rng = np.random.default_rng(14)
    B, n = 5, arm.n
    gains = [{"kp": rng.uniform(10.0, 900.0, n).tolist(), "kd": rng.uniform(5.0, 80.0, n).tolist()}
             for _ in range(B)]
    stacked = example.CompiledPDParams.stack([example.CompiledPDParams(**g) for g in gains])
    ctrl = example.CompiledPD(arm, stacked)
    assert make_controller("compiled-ctc-pd", arm).__class__ is example.CompiledPD     # registered by name
    Q, V = rng.uniform(-2.0, 2.0, (B, n)), rng.uniform(-3.0, 3.0, (B, n))
    ref = tuple(rng.uniform(-2.0, 2.0, (B, n)) for _ in range(3))
    out = ctrl.step(ctrl.initial_state(Q, V, DT), 0.0, Q, V, ref)
    kp = np.array([g["kp"] for g in gains])
    kd = np.array([g["kd"] for g in gains])
    e = Q - ref[0]
    a = ref[2] - kd * (V - ref[1]) - kp * e
    tau = np.array([pin.rnea(arm.model, arm.data, Q[b], V[b], a[b]) for b in range(B)])
    assert out.tau.shape == (B, n)
    np.testing.assert_allclose(out.tau, tau, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.diagnostics["e"], e, rtol=0, atol=1e-12)
    # one gain for the whole batch (scalars broadcast) gives the same law too
    one = example.CompiledPD(arm, kp=300.0, kd=35.0)
    tau1 = one.step(one.initial_state(Q, V, DT), 0.0, Q, V, ref).tau
    a1 = ref[2] - 35.0 * (V - ref[1]) - 300.0 * e
    np.testing.assert_allclose(tau1, [pin.rnea(arm.model, arm.data, Q[b], V[b], a1[b]) for b in range(B)],
                               rtol=0, atol=1e-12)
