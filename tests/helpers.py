"""Helpers shared by several test files (tests import this module, never another test file).

* :func:`fd_jacobian`: the finite-difference reference for derivatives (checked to be
  fourth order in ``test_fdiff.py``);
* :func:`synthetic_result`: a :class:`~dsmc_pin.results.SimulationResult` whose q(t) and
  fault schedule are known in closed form (for the replay tests);
* :data:`UR5_POSE`: a UR5 configuration away from singularities (rad);
* :func:`default_sigint`: a ``preexec_fn`` that gives a child process Ctrl-C at its default;
* :func:`load_script`: a script of ``scripts/`` imported as a module (they are not a package).
"""

from __future__ import annotations

import importlib.util
import signal
from pathlib import Path

import numpy as np

from dsmc_pin import Arm
from dsmc_pin.results import SimulationResult

#: A UR5 posture (rad) with the arm clear of the floor and of singularities.
UR5_POSE = np.array([0.0, -1.2, 1.4, -1.0, -1.5, 0.0])


def fd_jacobian(fun, x, h=1e-3):
    """∂fun/∂x by the five-point central stencil (error O(h⁴) + O(eps/h))."""
    assert h > 0 and np.ndim(x) == 1, f"fd_jacobian needs h > 0 and a 1-D point, got h={h}, shape {np.shape(x)}"
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((-fun(x + 2 * e) + 8 * fun(x + e) - 8 * fun(x - e) + fun(x - 2 * e)) / (12 * h))
    return np.array(cols).T


def synthetic_result(arm: Arm, *, duration=3.0, dt=0.01, faults=((1, 1.0, None),), pose=None) -> SimulationResult:
    """q_d = pose + 0.6 sin(w t), q = q_d + 0.05 sin(3 w t); fault i active on [onset, end)."""
    n = arm.n
    assert duration > 0 and dt > 0, (duration, dt)
    assert all(0 <= j < n and (end is None or end > on) for j, on, end in faults), f"bad synthetic faults {faults}"
    t = np.arange(int(round(duration / dt)) + 1) * dt
    w = 1.0 + 0.3 * np.arange(n)
    base = np.zeros(n) if pose is None else np.asarray(pose, dtype=float)
    q_ref = base + 0.6 * np.sin(np.outer(t, w))
    q = q_ref + 0.05 * np.sin(3 * np.outer(t, w))
    v, v_ref = np.gradient(q, dt, axis=0), np.gradient(q_ref, dt, axis=0)
    zeros = np.zeros_like(q)
    active = np.stack([(t >= on) & (t < (np.inf if end is None else end)) for _, on, end in faults], axis=1) \
        if faults else np.zeros((t.size, 0), dtype=bool)
    labels = [f"k{j} = 0.5 from {on:g} s" for j, on, _ in faults]
    meta = {"arm": arm.source.to_dict(), "arm_name": arm.name, "joint_names": list(arm.joint_names),
            "controller": {"name": "synthetic"},
            "faults": [{"type": "loss", "joint": j, "onset": on, "factor": 0.5} for j, on, _ in faults]}
    return SimulationResult(t=t, q=q, v=v, q_ref=q_ref, v_ref=v_ref, tau_cmd=zeros, tau_applied=zeros,
                            disturbance=zeros, fault_active=active,
                            fault_joints=np.array([j for j, _, _ in faults], dtype=int),
                            fault_labels=labels, meta=meta)


def default_sigint() -> None:
    """In a child process, Ctrl-C at its default: a test run started in the background (a
    CI script, nohup) inherits SIGINT ignored, and so would a campaign it starts, which
    then could not be interrupted the way a terminal interrupts it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def load_script(name: str):
    """``scripts/<name>.py`` imported as a module (its ``main`` not run)."""
    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"{name}_script", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
