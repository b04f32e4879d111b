"""The fixed-step simulator: one scenario (:func:`simulate`) or many in lockstep
(:func:`simulate_batch`), by one engine.

Timing (time is always ``k · dt``, never an accumulated sum):

* the plant is integrated with step ``dt`` (``"rk4"`` or semi-implicit ``"euler"``);
* the controller runs once per control period ``control_dt`` (an integer multiple of
  ``dt``), at t = k · control_dt, from the *measured* q, q̇ (plus optional sensor
  noise) and holds its torque until the next period;
* faults act on the held torque (evaluated at the start of each plant step);
  disturbances are evaluated at the integrator's stage times.

A scenario whose state turns non-finite or leaves the bounds (|q| <= q_max,
|q̇| <= v_max) is retired at that control period with an explicit reason; the other
scenarios of a batch carry on unchanged.  Nothing is drawn or slept inside the loop:
plot and replay the returned :class:`~dsmc_pin.results.SimulationResult`.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .controllers.base import Controller, ControllerParams
from .disturbances import NoDisturbance, SensorNoise, disturbance_table, is_zero_disturbance, stack_disturbances
from .errors import DimensionError, ParameterError, SimulationDiverged
from .faults import Fault, FaultBank
from .integrators import get_integrator, get_stepper
from .metrics import MetricsAccumulator, MetricsConfig
from .references import reference_table, stack_references
from .results import SimulationResult

__all__ = ["SimOptions", "Case", "CaseOutcome", "simulate", "simulate_batch"]


@dataclass(frozen=True)
class SimOptions:
    """Time steps and bounds of a run.

    duration : s, > 0.   dt : plant step, s, > 0.
    control_dt : controller period, s (default dt); must be an integer multiple of dt.
    integrator : ``"rk4"`` or ``"euler"`` (semi-implicit).
    record_every : record one sample per this many control periods (0: record nothing).
    q_max, v_max : divergence bounds on |q| (rad) and |q̇| (rad/s).
    """

    duration: float
    dt: float = 1e-3
    control_dt: float | None = None
    integrator: str = "rk4"
    record_every: int = 1
    q_max: float = 1e3
    v_max: float = 1e4
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    def __post_init__(self):
        for name in ("duration", "dt", "q_max", "v_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not np.isfinite(v) or v <= 0:
                raise ParameterError(f"{name} must be a finite number > 0, got {v!r}")
        cdt = self.dt if self.control_dt is None else self.control_dt
        if isinstance(cdt, bool) or not isinstance(cdt, (int, float, np.floating, np.integer)) \
                or not np.isfinite(cdt) or cdt <= 0:
            raise ParameterError(f"control_dt must be a finite number > 0, got {self.control_dt!r}")
        ratio = cdt / self.dt
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ParameterError(f"control_dt ({cdt!r} s) must be an integer multiple of dt ({self.dt!r} s); "
                                 f"their ratio is {ratio!r}")
        object.__setattr__(self, "control_dt", float(cdt))
        get_integrator(self.integrator)
        if isinstance(self.record_every, bool) or not isinstance(self.record_every, (int, np.integer)) \
                or self.record_every < 0:
            raise ParameterError(f"record_every must be an integer >= 0, got {self.record_every!r}")
        periods = self.duration / self.control_dt
        if abs(periods - round(periods)) > 1e-9 * max(1.0, periods):
            raise ParameterError(f"duration ({self.duration!r} s) must be an integer multiple of the control "
                                 f"period ({self.control_dt!r} s); their ratio is {periods!r}")
        if self.control_dt > self.duration:
            raise ParameterError(f"control_dt ({self.control_dt} s) is longer than the run ({self.duration} s)")

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.dt))

    @property
    def periods(self) -> int:
        """Number of control periods: the run covers [0, periods · control_dt)."""
        return int(round(self.duration / self.control_dt))


@dataclass
class Case:
    """One scenario's inputs to the engine."""

    controller: Controller
    reference: object
    q0: np.ndarray
    v0: np.ndarray | None = None
    faults: Sequence[Fault] = ()
    disturbance: object | None = None
    sensor_noise: SensorNoise | None = None
    record: bool = True
    meta: dict = field(default_factory=dict)


@dataclass
class CaseOutcome:
    """What the engine returns per scenario."""

    metrics: dict
    diverged: bool
    diverged_time: float | None
    diverged_reason: str | None
    result: SimulationResult | None


def simulate(plant, controller: Controller, reference, q0, v0=None, *, faults: Sequence[Fault] = (),
             disturbance=None, sensor_noise: SensorNoise | None = None, duration: float = 10.0,
             dt: float = 1e-3, control_dt: float | None = None, integrator: str = "rk4",
             record_every: int = 1, q_max: float = 1e3, v_max: float = 1e4,
             metrics: MetricsConfig = MetricsConfig(), raise_on_divergence: bool = False,
             meta: dict | None = None) -> SimulationResult:
    """Simulate one scenario and return its recorded result.

    ``plant`` is the :class:`~dsmc_pin.arm.Arm` that is integrated; ``controller`` may
    hold a different arm (model mismatch).  A diverging run returns a result with
    ``diverged=True`` and the time and reason in ``meta`` (samples up to the last
    finite state), or raises :class:`SimulationDiverged` if ``raise_on_divergence``.
    """
    opts = SimOptions(duration=duration, dt=dt, control_dt=control_dt, integrator=integrator,
                      record_every=record_every,
                      q_max=q_max, v_max=v_max, metrics=metrics)
    case = Case(controller, reference, q0, v0, faults, disturbance, sensor_noise, True, dict(meta or {}))
    out = simulate_batch(plant, [case], opts)[0]
    if out.diverged and raise_on_divergence:
        raise SimulationDiverged(out.diverged_time, out.diverged_reason)
    return out.result


def _validate_cases(plant, cases: Sequence[Case], opts: SimOptions):
    n = plant.n
    if not cases:
        raise ParameterError("simulate_batch needs at least one scenario")
    ctrl_type = type(cases[0].controller)
    for i, c in enumerate(cases):
        where = f"scenario {i}: " if len(cases) > 1 else ""
        if not isinstance(c.controller, Controller):
            raise ParameterError(f"{where}controller must be a dsmc_pin Controller, got {type(c.controller).__name__}")
        if type(c.controller) is not ctrl_type or c.controller.arm is not cases[0].controller.arm:
            raise ParameterError(f"{where}a batch must share one controller type and one controller arm")
        if c.controller.n != n:
            raise DimensionError(f"{where}controller arm has {c.controller.n} joints, plant has {n}")
        try:
            q0 = np.asarray(c.q0, dtype=float)
            v0 = np.zeros(n) if c.v0 is None else np.asarray(c.v0, dtype=float)
        except (TypeError, ValueError):
            raise ParameterError(f"{where}q0 and v0 must be {n} numbers each, got {c.q0!r}, {c.v0!r}") from None
        for name, x in (("q0", q0), ("v0", v0)):
            if x.shape != (n,):
                raise DimensionError(f"{where}{name} must have shape ({n},), got {x.shape}")
            if not np.all(np.isfinite(x)):
                raise DimensionError(f"{where}{name} must be finite, got {x.tolist()}")
        c.q0, c.v0 = q0, v0
        if getattr(c.reference, "n", n) != n:
            raise DimensionError(f"{where}reference has {c.reference.n} joints, plant has {n}")
        if c.disturbance is None:
            c.disturbance = NoDisturbance(n)
        if getattr(c.disturbance, "n", n) != n:
            raise DimensionError(f"{where}disturbance has {c.disturbance.n} joints, plant has {n}")
        if c.sensor_noise is not None and c.sensor_noise.n not in (None, n):
            raise DimensionError(f"{where}sensor noise has {c.sensor_noise.n} joints, plant has {n}")
        resolved = []
        for f in c.faults:
            if not isinstance(f, Fault):
                raise ParameterError(f"{where}faults must be dsmc_pin Fault objects, got {type(f).__name__}")
            f = f.resolve(plant.joint_names)
            if f.onset >= opts.duration:
                raise ParameterError(f"{where}fault onset {f.onset} s is outside the run [0, {opts.duration}) s")
            resolved.append(f)
        c.faults = resolved


def simulate_batch(plant, cases: Sequence[Case], opts: SimOptions, threads: int | None = None) -> list[CaseOutcome]:
    """Simulate B scenarios of one plant arm in lockstep (see module doc).

    All cases share the controller type and controller arm; gains, references,
    faults, disturbances, noise and initial states may differ.  Dynamics of the whole
    batch go through Pinocchio's OpenMP routines on ``threads`` threads (all cores by
    default, or ``DSMC_PIN_THREADS``), the controllers' inverse dynamics included.
    Scenarios with ``record=False`` keep only their metrics.

    How the loop is kept cheap (docs/performance.md): references, disturbances and
    sensor noise are pure functions of time, so they are tabulated for a block of
    control periods at once; a single scenario is integrated on 1-D arrays with
    Pinocchio's ``aba`` called directly; masks are only applied once a scenario has
    retired; divergence is detected by one sum of squares per state, with the exact
    per-scenario tests run only when that sum is out of bounds.
    """
    cases = list(cases)
    _validate_cases(plant, cases, opts)
    t_wall = _time.perf_counter()
    B, n = len(cases), plant.n
    Tc, dt, m, N = opts.control_dt, opts.dt, opts.substeps, opts.periods
    stepper = get_stepper(opts.integrator)
    step_plant = stepper.make(dt)
    offsets = stepper.offsets(dt)

    c0 = cases[0].controller
    params = ControllerParams.stack([c.controller.params for c in cases])
    controller = c0 if params is c0.params else type(c0)(c0.arm, params)
    reference = stack_references([c.reference for c in cases])
    disturbance = stack_disturbances([c.disturbance for c in cases])
    noise = SensorNoise.sampler([c.sensor_noise for c in cases], n, Tc)
    bank = FaultBank([c.faults for c in cases], n, horizon=opts.duration)
    acc_metrics = MetricsAccumulator(B, n, [c.faults for c in cases], Tc, opts.metrics)

    Q0 = np.stack([c.q0 for c in cases])
    Q = Q0.copy()
    V = np.stack([c.v0 for c in cases])
    active = np.ones(B, dtype=bool)
    div_time = np.full(B, np.nan)
    div_reason: list[str | None] = [None] * B

    re = opts.record_every
    rec_idx = [b for b, c in enumerate(cases) if c.record] if re else []
    n_rec = -(-N // re) if rec_idx else 0
    rec = _Recorder(rec_idx, n_rec, n, len(bank.flat), B) if rec_idx else None
    rec_frozen: dict[int, int] = {}   # samples recorded while active, for retired scenarios
    stored = 0

    single = B == 1
    zero_dist = is_zero_disturbance(disturbance)
    k_hat_key = "k_hat" if "k_hat" in controller.estimate_keys else None
    has_faults = bool(bank.flat)
    # Divergence test: sum(q²) < q_max² implies every |q_i| < q_max (and finite);
    # only when it fails are the exact per-scenario tests run.
    q2, v2 = opts.q_max * opts.q_max, opts.v_max * opts.v_max
    inf = np.inf
    per_period = B * n * (3 + (2 if noise is not None else 0) + (0 if zero_dist else len(offsets) * m)
                          + (1 if rec is not None else 0) + (3 if k_hat_key else 2))
    K = max(1, min(N, _TABLE_BUDGET // max(per_period, 1)))
    # Metrics samples of the current block of periods, handed to the accumulator at once.
    E_buf, TAU_buf = np.empty((K, B, n)), np.empty((K, B, n))
    KH_buf = np.empty((K, B, n)) if k_hat_key else None
    ACT_buf = np.empty((K, B), dtype=bool)
    block_masked = False   # ACT_buf rows are valid (some scenario retired in this block)
    n_buf = 0

    def tables(k0, k1):
        """References, noise and stage disturbances for control periods [k0, k1)."""
        tk = np.arange(k0, k1) * Tc                    # k · Tc, as in the loop
        ref = reference_table(reference, tk)
        if single:
            ref = tuple(x[:, None] if x.ndim == 2 else x for x in ref)
        nz = noise.table(tk) if noise is not None else None
        stage = ()
        if not zero_dist:
            tj = np.arange(k0 * m, k1 * m) * dt        # (k · m + j) · dt
            stage = [disturbance_table(disturbance, tj if off == 0.0 else tj + off) for off in offsets]
        if rec is not None:
            if stage and m == 1 and Tc == dt and offsets[0] == 0.0:
                dk = stage[0]
            else:
                dk = disturbance_table(disturbance, tk)
            rec.store_signals(k0, k1, re, ref[0], ref[1], dk)
        if single:
            stage = [x[:, 0] if x.ndim == 3 else x for x in stage]
        return ref, nz, stage

    def retire(mask, t, reason):
        nonlocal all_active
        for b in np.flatnonzero(mask):
            div_time[b] = t
            div_reason[b] = reason
            if rec is not None and cases[b].record:
                rec_frozen[int(b)] = stored
        active[mask] = False
        all_active = False

    def flush():
        nonlocal n_buf, block_masked
        if n_buf:
            acc_metrics.update_block(np.arange(chunk0, chunk0 + n_buf) * Tc, E_buf[:n_buf], TAU_buf[:n_buf],
                                     ACT_buf[:n_buf] if block_masked else None,
                                     KH_buf[:n_buf] if KH_buf is not None else None)
        n_buf, block_masked = 0, False

    all_active = True
    same_t = m == 1 and Tc == dt    # control and plant times coincide: k · Tc == k · dt
    fd = plant._forward_dynamics_kernel(B)
    n_stages = len(offsets)
    with plant.batch_threads(threads), controller.arm.batch_threads(threads), np.errstate(all="ignore"):
        (RQ, RV, RA), NZ, D = tables(0, K)
        chunk0, chunk1 = 0, K
        if NZ is None:
            Qm, Vm = Q, V
        else:
            Qm, Vm = Q + NZ[0][0], V + NZ[1][0]
        state = controller.initial_state(Qm, Vm, Tc)
        q, v = (Q[0], V[0]) if single else (Q, V)
        for k in range(N):
            if k >= chunk1:
                flush()
                chunk0, chunk1 = k, min(N, k + K)
                (RQ, RV, RA), NZ, D = tables(chunk0, chunk1)
            kk = k - chunk0
            t = k * Tc
            if NZ is None:
                Qm, Vm = Q, V
            else:
                Qm, Vm = Q + NZ[0][kk], V + NZ[1][kk]
            qd = RQ[kk]
            tau, state, diag = controller.step(state, t, Qm, Vm, (qd, RV[kk], RA[kk]))
            tf = tau.ravel()
            if not tf @ tf < inf:   # some torque is not finite (or merely huge): test exactly
                bad_tau = active & ~np.isfinite(tau).all(axis=1)
                if bad_tau.any():
                    retire(bad_tau, t, "controller produced a non-finite torque")
            if not all_active:
                tau = np.where(active[:, None], tau, 0.0)
            E_buf[kk] = Q - qd
            TAU_buf[kk] = tau
            if KH_buf is not None:
                KH_buf[kk] = diag[k_hat_key]
            if not all_active:
                if not block_masked:
                    ACT_buf[:kk] = True
                    block_masked = True
                ACT_buf[kk] = active
            n_buf = kk + 1
            UF = bank.apply(t, tau) if same_t else None   # t == (k·m + 0)·dt: one evaluation
            if rec is not None and k % re == 0:
                rec.store(k // re, Q, V, tau, UF if same_t else bank.apply(t, tau),
                          bank.flags(t) if has_faults else None, diag)
                stored = k // re + 1
            for j in range(m):
                if not same_t:
                    UF = bank.apply((k * m + j) * dt, tau)
                if single:
                    UF = UF[0]
                jj = kk * m + j
                inputs = (UF,) * n_stages if zero_dist else [UF + d[jj] for d in D]
                q, v = step_plant(fd, q, v, inputs)
            if single:
                Q, V = q[None], v[None]
                ok = q @ q < q2 and v @ v < v2
            else:
                Q, V = q, v
                qf, vf = Q.ravel(), V.ravel()
                ok = qf @ qf < q2 and vf @ vf < v2
            if not ok or not all_active:
                t_end = (k + 1) * Tc
                bad = active & ~(np.isfinite(Q).all(axis=1) & np.isfinite(V).all(axis=1))
                if bad.any():
                    retire(bad, t_end, "non-finite state")
                over_q = active & (np.abs(Q) > opts.q_max).any(axis=1)
                if over_q.any():
                    retire(over_q, t_end, f"|q| exceeded q_max = {opts.q_max:g} rad")
                over_v = active & (np.abs(V) > opts.v_max).any(axis=1)
                if over_v.any():
                    retire(over_v, t_end, f"|dq| exceeded v_max = {opts.v_max:g} rad/s")
                if not all_active:
                    # Retired scenarios are parked at a finite state with zero torque so that
                    # they cannot disturb the batch; their numbers are no longer read.
                    dead = ~active
                    Q[dead], V[dead] = Q0[dead], 0.0
                    if not active.any():
                        break
        flush()
    wall = _time.perf_counter() - t_wall

    outcomes = []
    rec_pos = {b: r for r, b in enumerate(rec_idx)}
    for b, c in enumerate(cases):
        diverged = not np.isnan(div_time[b])
        run_time = float(div_time[b]) if diverged else N * Tc
        metrics = acc_metrics.finish(b, run_time)
        metrics.update(diverged=diverged, diverged_time=None if not diverged else float(div_time[b]),
                       diverged_reason=div_reason[b], wall_time_s=wall / B,
                       steps=int(round(run_time / dt)))
        result = None
        if rec is not None and c.record:
            meta = _meta(plant, c, opts, metrics, run_time, wall / B)
            result = rec.result(rec_pos[b], rec_frozen.get(b, stored), bank, b, meta, Tc, re)
        outcomes.append(CaseOutcome(metrics, diverged, metrics["diverged_time"], div_reason[b], result))
    return outcomes


#: Floats of tabulated signals (references, disturbances, noise) per block of control
#: periods: 2**20 floats = 8 MiB.  A single scenario tabulates its whole run at once.
_TABLE_BUDGET = 1 << 20


def _meta(plant, case: Case, opts: SimOptions, metrics: dict, run_time: float, wall: float) -> dict:
    ctrl = case.controller
    return {
        **case.meta,
        "arm": plant.source.to_dict(),
        "arm_name": plant.name,
        "joint_names": list(plant.joint_names),
        "controller": ctrl.describe(),
        "controller_arm": ctrl.arm.source.to_dict(),
        "reference": case.reference.to_dict() if hasattr(case.reference, "to_dict") else repr(case.reference),
        "disturbance": case.disturbance.to_dict() if hasattr(case.disturbance, "to_dict") else repr(case.disturbance),
        "sensor_noise": None if case.sensor_noise is None else case.sensor_noise.to_dict(),
        "faults": [f.to_dict() for f in case.faults],
        "q0": case.q0.tolist(), "v0": case.v0.tolist(),
        "duration": opts.duration, "duration_run": run_time, "dt": opts.dt, "control_dt": opts.control_dt,
        "integrator": opts.integrator, "record_every": opts.record_every,
        "diverged": metrics["diverged"], "diverged_time": metrics["diverged_time"],
        "diverged_reason": metrics["diverged_reason"], "wall_time_s": wall,
        "metrics": metrics,
    }


class _Recorder:
    """Preallocated histories (samples, R, n) of the R recorded scenarios.

    The state, torques, fault flags and diagnostics are written once per recorded
    control period; references and disturbances, which do not depend on the state,
    are copied a block of periods at a time from the simulator's tables.
    """

    def __init__(self, idx, n_samples, n, n_faults, B):
        R = len(idx)
        self.idx = np.asarray(idx)
        self.all = R == B          # every scenario recorded: no gather needed
        shape = (n_samples, R, n)
        self.arrays = {k: np.zeros(shape) for k in ("q", "v", "q_ref", "v_ref", "tau_cmd", "tau_applied", "disturbance")}
        self._q, self._v = self.arrays["q"], self.arrays["v"]
        self._tau, self._tau_f = self.arrays["tau_cmd"], self.arrays["tau_applied"]
        self.flags = np.zeros((n_samples, n_faults), dtype=bool)
        self.diag: dict[str, np.ndarray] = {}
        self.shape = shape

    def store(self, i, Q, V, tau, tau_f, flags, diag):
        if self.all:
            self._q[i], self._v[i], self._tau[i], self._tau_f[i] = Q, V, tau, tau_f
            for k, x in diag.items():
                d = self.diag.get(k)
                if d is None:
                    d = self.diag[k] = np.zeros(self.shape)
                d[i] = x
        else:
            ix = self.idx
            self._q[i], self._v[i], self._tau[i], self._tau_f[i] = Q[ix], V[ix], tau[ix], tau_f[ix]
            for k, x in diag.items():
                d = self.diag.get(k)
                if d is None:
                    d = self.diag[k] = np.zeros(self.shape)
                d[i] = x[ix]
        if flags is not None:
            self.flags[i] = flags

    def _rows(self, table, rows):
        x = table[rows]
        if x.ndim == 2:          # one signal for the whole batch: (k, n) -> (k, 1, n)
            return x[:, None]
        if not self.all and x.shape[1] != 1:
            return x[:, self.idx]
        return x

    def store_signals(self, k0, k1, every, q_ref, v_ref, dist):
        """References and disturbance of the recorded periods in [k0, k1) from tables (k1 − k0, ...)."""
        i0, i1 = -(-k0 // every), -(-k1 // every)
        if i1 <= i0:
            return
        rows = np.arange(i0, i1) * every - k0
        a = self.arrays
        a["q_ref"][i0:i1] = self._rows(q_ref, rows)
        a["v_ref"][i0:i1] = self._rows(v_ref, rows)
        a["disturbance"][i0:i1] = self._rows(dist, rows)

    def result(self, r, count, bank: FaultBank, b, meta, Tc, every) -> SimulationResult:
        sl = slice(0, count)
        fidx = [i for i, (bb, _) in enumerate(bank.flat) if bb == b]
        est_keys = set(meta["controller"].get("estimate_keys", ())) or {"k_hat", "d_hat"}
        est = {k: v[sl, r].copy() for k, v in self.diag.items() if k in est_keys}
        sliding = {k: v[sl, r].copy() for k, v in self.diag.items() if k not in est_keys}
        a = {k: v[sl, r].copy() for k, v in self.arrays.items()}
        t = (np.arange(count) * every) * Tc         # k · Tc with k = i · record_every
        return SimulationResult(
            t=t, fault_active=self.flags[sl][:, fidx].copy(),
            fault_joints=np.array([bank.flat[i][1].joint for i in fidx], dtype=int),
            fault_labels=[bank.flat[i][1].label() for i in fidx], estimates=est, sliding=sliding, meta=meta, **a)
