"""The engine: one batch of prepared scenarios assembled into the loop's stages and
driven block by block (:class:`Run`).

Assembly gives every stage its parameters and its state once (sensors, controller,
diagnosis, actuators, faults and transmission, disturbance, plant, recorder, metrics,
watch); then, for each block of control periods, the stages tabulate their pure-time
signals, the block runs (compiled, or period by period from Python:
:func:`~dsmc_pin.loop.plan` decides), and the block's samples go to the metrics.
Between blocks the engine reports progress; a Ctrl-C lands there too.
"""

from __future__ import annotations

import inspect
import time as _time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from . import bus as S
from . import native
from .actuators import ActuatorBank
from .arm_loading import default_threads
from .cases import Case, CaseOutcome, SimOptions
from .controllers.base import CompiledController, ControllerParams, SlotDiagnostics, controller_rows, joint_constant
from .disturbances import disturbance_args, stack_disturbances
from .dynamics import arm_kernel
from .faults import FaultBank
from .integrators import WORK_ROWS, get_stepper
from .loop import (
    Clock,
    ControllerArgs,
    LoopArgs,
    block_kernel,
    checked_output,
    head_rows,
    no_diagnosis,
    no_transmission,
    plan,
    rest_rows_kernel,
    run_python_periods,
)
from .metrics import MetricsAccumulator, MetricsArgs
from .outcomes import outcomes
from .plant import PlantArgs, plant_args
from .recording import Recorder
from .references import reference_args, stack_references
from .sensors import SensorBank
from .transmission import TransmissionStage
from .watch import WatchArgs, reason

__all__ = ["Run", "TABLE_BUDGET", "sensor_facts"]

#: Floats of tabulated signals per block of control periods (2**20 floats = 8 MiB).
TABLE_BUDGET = 1 << 20
#: A block ends at least this often (periods), for progress reports and Ctrl-C.
BLOCK_MAX = 2000


class Run:
    """One batch of prepared cases (:func:`~dsmc_pin.cases.prepare_cases`) on one plant."""

    def __init__(self, plant, cases: Sequence[Case], opts: SimOptions, threads: int | None = None):
        self.plant, self.cases, self.opts = plant, list(cases), opts
        self.B, self.n = B, n = len(cases), plant.n
        assert opts.control_dt is not None                      # set by SimOptions.__post_init__
        self.T: float = float(opts.control_dt)
        self.dt, self.m, self.N = float(opts.dt), opts.substeps, opts.periods
        self.threads = threads or default_threads()
        self.controller = self._stacked_controller()
        self.reference = stack_references([c.reference for c in cases])
        self.disturbance = stack_disturbances([c.disturbance for c in cases])
        self.stepper = get_stepper(opts.integrator)
        self.offsets = self.stepper.offsets(self.dt)
        self.diagnosis = self._diagnosis_stage()
        self.plan = plan(self.controller, B, self.threads, self.diagnosis is not None, native.AVAILABLE)
        C = self.plan.workers
        self.sensors = SensorBank([c.sensors for c in cases], n, self.T,
                                  wrap=getattr(plant, "continuous", None), faults=[c.faults for c in cases])
        self.actuators = ActuatorBank([c.actuators for c in cases], n, self.T, self.dt).args()
        self.faults = FaultBank([c.faults for c in cases], n, horizon=opts.duration)
        self.transmission = TransmissionStage([c.faults for c in cases])
        self.metrics = MetricsAccumulator(B, n, [c.faults for c in cases], self.T, opts.metrics,
                                          end=self.N * self.T)
        q0 = np.stack([c.q0 for c in cases])
        v0 = np.stack([np.asarray(c.v0, dtype=float) for c in cases])
        self.plant_args = self._plant_args(q0, v0, C)
        self.bus = np.zeros((S.NSIG, B, n))
        self.codes = np.zeros((B, n), dtype=np.int64)
        self.fdi = np.zeros((B, n), dtype=np.int64)
        #: the codes the accommodation acted on (what the controller was given), (B, n)
        self.acted = np.zeros((B, n), dtype=np.int64)
        self.continuous = np.asarray(getattr(plant, "continuous", np.zeros(n, dtype=bool)), dtype=np.bool_)
        self.watch = WatchArgs(float(opts.q_max), float(opts.v_max), ~self.continuous, np.ones(B, dtype=np.bool_),
                               np.zeros(B, dtype=np.int64), np.zeros(B, dtype=np.int64))
        self.K = max(1, min(self.N, BLOCK_MAX, TABLE_BUDGET // max(B * n * (6 + self.m * (4 + len(self.offsets))), 1)))
        self.scratch = np.zeros((C, 3, n))
        self.park = np.zeros((2, B, n))
        self.recorder = Recorder([], self.N, 0, n, len(self.faults.flat), B)      # until the controller is bound
        self._first_measurement()
        self._bind_controller()
        rec_idx = [b for b, c in enumerate(cases) if c.record] if opts.record_every else []
        self.recorder = Recorder(rec_idx, self.N, opts.record_every, n, len(self.faults.flat), B,
                                 diag_names=self.diag_names, codes=self.diagnosis is not None,
                                 base=bool(getattr(plant, "floating", False)),
                                 lock=any(f.role == "lock" for _, f in self.faults.flat))
        self.wall = 0.0

    # ------------------------------------------------------------------ assembly
    def _stacked_controller(self):
        c0 = self.cases[0].controller
        params = ControllerParams.stack([c.controller.params for c in self.cases])
        return c0 if params is c0.params else type(c0)(c0.arm, params)

    def _plant_args(self, q0, v0, C: int) -> PlantArgs:
        Q, V = _initial_state(self.plant, q0, v0)
        return plant_args(self.plant, Q, V, len(self.offsets), self.dt, C, WORK_ROWS)

    def _diagnosis_stage(self):
        """(Diagnoser, state, the note of why it does not run) or None: the diagnosis
        runs when every case asks for it and the controller gives a residual."""
        asked = [c.diagnosis for c in self.cases]
        if all(p is None for p in asked):
            self.diagnosis_note = None
            return None
        from .diagnosis import Diagnoser, DiagnosisParams
        from .errors import ParameterError

        first = asked[0]
        if any(p is None or p != first for p in asked):
            raise ParameterError("a batch must share one diagnosis setting (all scenarios with the same "
                                 "DiagnosisParams, or none)")
        if self.controller.residual_filter() is None:
            self.diagnosis_note = (f"not run: controller {self.controller.name!r} gives no momentum residual "
                                   "(diagnostics key 'residual')")
            return None
        self.diagnosis_note = None
        assert isinstance(first, DiagnosisParams)               # checked by prepare_cases
        # the limits size the probe of a joint made passive or locked (Diagnoser.probe)
        u_max = joint_constant(getattr(self.controller.params, "u_max", np.inf), self.B, self.n)
        d = Diagnoser(first, self.n, self.B, self.T, u_max, sensor_facts(self.cases, self.n, u_max))
        return [d, d.initial_state(), [[] for _ in range(self.B)]]

    def _args(self, k0: int, k1: int) -> LoopArgs:
        """Every stage's arguments for the block [k0, k1)."""
        B, n, m, K = self.B, self.n, self.m, k1 - k0
        tj = np.arange(k0 * m, k1 * m) * self.dt
        met = self._metrics_buffer(k0, K)
        return LoopArgs(Clock(float(self.T), float(self.dt), m, k0), self.bus,
                        reference_args(self.reference, k0, k1, self.T, B), self.sensors.args(k0, k1),
                        self.actuators, self.faults.args(tj), self.transmission.args(tj),
                        disturbance_args(self.disturbance, k0, k1, self.T, self.dt, m, self.offsets, B, n),
                        self.plant_args, (), self.codes, self.fdi, self.recorder.args, met, self.watch, self.park,
                        self.scratch, self.plan.workers)

    def _metrics_buffer(self, k0: int, K: int) -> MetricsArgs:
        B, n = self.B, self.n
        return MetricsArgs((k0 + np.arange(K)) * self.T, np.zeros((K, B, n)), np.zeros((K, B, n)),
                           np.zeros((K, B, n)), np.zeros((K, B, n)), np.ones((K, B, n)), np.zeros((K, B), np.bool_),
                           self.khat, self.continuous)

    def _first_measurement(self) -> None:
        """Period 0's reference and measurement on the bus (what the controller is bound with)."""
        self.khat = -1
        L = self._args(0, 1)
        head_rows(0, L)
        self.park[0], self.park[1] = self.bus[S.QM], self.bus[S.VM]

    def _bind_controller(self) -> None:
        ctrl, B, n = self.controller, self.B, self.n
        qm, vm = self.bus[S.QM].copy(), self.bus[S.VM].copy()
        self.first_out = None
        if isinstance(ctrl, CompiledController) and type(ctrl).step is CompiledController.step:
            bound = ctrl.bind(qm, vm, self.T)
            self.diag_names = tuple(ctrl.diagnostics)
            self.ctrl_args = ControllerArgs(bound.P, bound.S, bound.D, arm_kernel(ctrl.arm, self.plan.workers))
            self.D = bound.D
        else:
            self.state = ctrl.initial_state(qm, vm, self.T)
            ref = (self.bus[S.QD].copy(), self.bus[S.VD].copy(), self.bus[S.AD].copy())
            self.first_out = checked_output(ctrl, ctrl.step(self.state, 0.0, qm, vm, ref), (B, n))
            self.diag_names = tuple(self.first_out.diagnostics)
            self.D = np.zeros((len(self.diag_names), B, n))
        keys = ctrl.estimate_keys
        self.khat = self.diag_names.index("k_hat") if "k_hat" in keys and "k_hat" in self.diag_names else -1

    # ------------------------------------------------------------------ driving
    def drive(self, progress: Callable[[int, int], None] | None = None) -> None:
        """Run every block of the run (see the module doc)."""
        t0 = _time.perf_counter()
        block = self._block_runner()
        pool = ThreadPoolExecutor(self.plan.workers) if self.plan.workers > 1 else None
        try:
            with np.errstate(all="ignore"):
                k0 = 0
                while k0 < self.N and self.watch.live.any():
                    k1 = min(self.N, k0 + self.K)
                    L = self._args(k0, k1)
                    block(k0, k1, L, pool)
                    self.metrics.update_block(L.met.t, L.met.E, L.met.TAU, L.met.ACTIVE,
                                              L.met.K_HAT if self.khat >= 0 else None, tau_applied=L.met.TAU_A,
                                              k_true=None if self.faults.empty else L.met.K_TRUE)
                    k0 = k1
                    if progress is not None:
                        progress(k0, self.N)
        finally:
            if pool is not None:
                pool.shutdown()
        if progress is not None and k0 < self.N:
            progress(self.N, self.N)
        self.wall = _time.perf_counter() - t0

    def _block_runner(self) -> Callable:
        transmit = self.transmission.kernel or no_transmission
        integrator = self.stepper.row
        if self.plan.compiled:
            kern = block_kernel(type(self.controller), integrator, no_diagnosis, transmit)
            C, B, W = self.ctrl_args, self.B, self.plan.workers
            shares = [(c, c * B // W, (c + 1) * B // W) for c in range(W)]

            def compiled(k0, k1, L, pool):
                if pool is None:
                    kern(k0, k1, L, C, 0, 0, B)
                else:
                    for f in [pool.submit(kern, k0, k1, L, C, c, lo, hi) for c, lo, hi in shares]:
                        f.result()
            return compiled
        rest = rest_rows_kernel(integrator, transmit)
        step = self._python_step()
        diagnose = self._python_diagnosis()
        check = self._python_sensor_check()
        if check is not None:
            controller_step = step

            def step(k, t, bus):
                check(k, t, bus)
                controller_step(k, t, bus)
        return lambda k0, k1, L, pool: run_python_periods(k0, k1, L, step, rest, diagnose, self.D)

    def _python_step(self) -> Callable:
        ctrl, shape = self.controller, (self.B, self.n)
        if isinstance(ctrl, CompiledController) and type(ctrl).step is CompiledController.step:
            rows = controller_rows(type(ctrl))
            C = self.ctrl_args

            def compiled_step(k, t, bus):
                rows(t, C.P, C.S, C.D, bus, self.codes, C.dyn)
            return compiled_step
        names = self.diag_names

        def step(k, t, bus):
            if k == 0 and self.first_out is not None:
                out, self.first_out = self.first_out, None
            else:
                out = checked_output(ctrl, ctrl.step(self.state, t, bus[S.QM], bus[S.VM],
                                                     (bus[S.QD], bus[S.VD], bus[S.AD])), shape)
            bus[S.TAU] = out.tau
            self.state = out.state
            diag = out.diagnostics
            if diag.__class__ is SlotDiagnostics and diag.array is self.D:
                return
            for i, name in enumerate(names):
                self.D[i] = diag[name]
        return step

    def _python_diagnosis(self) -> Callable | None:
        """The diagnosis stage after the controller's command, once per period.

        The recorded ``fdi_code`` is the diagnosis's classification; the controller is
        given only what it may act on (:meth:`~dsmc_pin.diagnosis.Diagnoser.actionable`:
        a lost class once a second window confirmed it, never a sensor-fault class as a
        lost joint).  A joint it made passive or locked is commanded the diagnosis's
        bounded probe next period (written into the DSMC state's ``probe`` before the
        controller runs), and a joint given back restarts its estimator (the
        controller's ``give_back``)."""
        if self.diagnosis is None:
            return None
        from .diagnosis import is_lost

        ctrl = self.controller
        accommodate = np.array([c.accommodate for c in self.cases])[:, None]
        keys = [k for k in ("residual", "k_hat", "k_var", "d_hat") if k in self.diag_names]
        idx = [self.diag_names.index(k) for k in keys]
        compiled = isinstance(ctrl, CompiledController)
        can = compiled or hasattr(ctrl, "accommodate")
        St = self.ctrl_args.S if compiled and hasattr(self, "ctrl_args") else None
        probe_row = getattr(St, "probe", None)
        give_back = getattr(ctrl, "give_back", None) if St is not None else None
        T = self.T

        predictions = getattr(ctrl, "predictions", None) if St is not None else None
        takes_probe = can and not compiled and "probe" in inspect.signature(ctrl.accommodate).parameters

        def diagnose(k, t):
            d, d_state, log = self.diagnosis
            diag: dict[str, np.ndarray] = {key: self.D[i] for key, i in zip(keys, idx, strict=True)}
            if predictions is not None:
                diag["q_pred"], diag["v_pred"] = predictions(self.ctrl_args.P, St)
            d_state, new = d.step(d_state, t, self.bus[S.USAT], self.bus[S.VM], diag, v_ref=self.bus[S.VD],
                                  e_track=self.bus[S.QD] - self.bus[S.QM])
            self.diagnosis[1] = d_state
            changed = (new != self.fdi).any(axis=1)
            if changed.any():
                for b in np.flatnonzero(changed):
                    log[b].append((t, new[b].copy()))
                self.fdi[:] = new
            if not can:
                return
            acc = np.where(accommodate, d.actionable(d_state), 0)
            self.acted[:] = acc
            if compiled:
                was_lost = is_lost(self.codes)
                self.codes[:] = acc
                if probe_row is not None:
                    # the probe of the next period (time t + T), for the joints acted on
                    probe_row[:] = np.where(is_lost(acc), d.probe(d_state, t + T), 0.0)
                if give_back is not None:
                    back = was_lost & ~is_lost(acc)
                    if back.any():
                        give_back(self.ctrl_args.P, St, back)
            elif changed.any() or acc.any():
                if takes_probe:       # a Python controller that commands the probe to lost joints
                    self.state = ctrl.accommodate(self.state, acc,
                                                  probe=np.where(is_lost(acc), d.probe(d_state, t + T), 0.0))
                else:
                    self.state = ctrl.accommodate(self.state, acc)
        return diagnose

    def _python_sensor_check(self) -> Callable | None:
        """The diagnosis's sensor check, before the controller (Diagnoser.check_sensors):
        a reading no torque can explain is replaced on the bus by the controller's own
        prediction, a detected encoder offset removed.  It needs the controller's
        predictions (a compiled DSMC's ``predictions``); none at period 0.  The bus's
        q_m, q̇_m rows (and so the recorded ``q_meas``, ``v_meas``) are then what the
        controller used."""
        if self.diagnosis is None or not isinstance(self.controller, CompiledController) \
                or not hasattr(self.controller, "predictions") or not hasattr(self, "ctrl_args"):
            return None

        def check(k, t, bus):
            if k == 0:
                return
            d, d_state, _ = self.diagnosis
            d_state, q_use, v_use = d.check_sensors(d_state, t, bus[S.QM], bus[S.VM])
            self.diagnosis[1] = d_state
            bus[S.QM], bus[S.VM] = q_use, v_use
        return check

    # ------------------------------------------------------------------ results
    def outcomes(self) -> list[CaseOutcome]:
        W, T = self.watch, self.T
        div_time = np.full(self.B, np.nan)
        div_reason: list[str | None] = [None] * self.B
        for b in np.flatnonzero(~W.live):
            text, after = reason(int(W.code[b]), self.opts.q_max, self.opts.v_max)
            k = int(W.period[b])
            div_time[b], div_reason[b] = ((k + 1) * T if after else k * T), text
        log = None if self.diagnosis is None else self.diagnosis[2]
        accommodated = [c.accommodate and (isinstance(self.controller, CompiledController)
                                           or hasattr(self.controller, "accommodate")) for c in self.cases]
        held = self.D[self.diag_names.index("k_held")] if "k_held" in self.diag_names else None
        return outcomes(self.plant, self.cases, self.opts, self.metrics, self.recorder, self.faults, div_time,
                        div_reason, self.wall, log, self.diagnosis_note, accommodated,
                        self.controller.estimate_keys, held, self.acted)


def sensor_facts(cases, n: int, u_max: np.ndarray, samples: int = 64) -> dict:
    """What the diagnosis's sensor check is told (:class:`~dsmc_pin.sensor_check.SensorCheck`):
    per scenario and joint the encoder's count Δ (rad, 0: none) and white noise (rad),
    whether the velocity is measured and its noise (rad/s), and a_max (rad/s²), the
    largest acceleration a change of the delivered torques of at most two joints at once
    can cause: max over q of the sum of the two largest |M⁻¹(q)_ij| 2 u_max,j, over the
    initial configuration and ``samples`` configurations drawn (seed 0) within the joint
    limits (or ±π) of the controller's model (inf without torque limits: no jump is then
    impossible)."""
    arm = cases[0].controller.arm
    B = len(cases)
    lo, hi = np.asarray(arm.lower_limits, dtype=float), np.asarray(arm.upper_limits, dtype=float)
    ok = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    lo, hi = np.where(ok, np.maximum(lo, -np.pi), -np.pi), np.where(ok, np.minimum(hi, np.pi), np.pi)
    qs = np.random.default_rng(0).uniform(lo, hi, (samples, n))
    a_max = np.zeros((B, n))
    for b, c in enumerate(cases):
        lim = 2.0 * u_max[b]
        if not np.all(np.isfinite(lim)):
            a_max[b] = np.inf
            continue
        for q in np.concatenate([np.asarray(c.q0, dtype=float)[None], qs]):
            terms = np.sort(np.abs(np.linalg.inv(arm.mass_matrix(q))) * lim[None, :], axis=1)
            a_max[b] = np.maximum(a_max[b], terms[:, -2:].sum(axis=1))      # two faults at once at most
    step = np.zeros((B, n))
    q_white, v_white = np.zeros((B, n)), np.zeros((B, n))
    v_measured = np.ones(B, dtype=bool)
    for b, c in enumerate(cases):
        s = c.sensors
        if s is None:
            continue
        if s.counts_per_rev is not None:
            step[b] = 2.0 * np.pi / np.broadcast_to(np.asarray(s.counts_per_rev, dtype=float), (n,))
        q_white[b] = np.broadcast_to(np.asarray(s.q_std, dtype=float), (n,))
        v_white[b] = np.broadcast_to(np.asarray(s.v_std, dtype=float), (n,))
        v_measured[b] = s.velocity == "measured"
    return {"a_max": a_max, "q_step": step, "q_white": q_white, "v_measured": v_measured, "v_white": v_white}


def _initial_state(plant, q0: np.ndarray, v0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plant's full state (B, nq), (B, nv) from the joints' initial angles and rates."""
    if getattr(plant, "floating", False):
        pairs = [plant.full_state(q, v) for q, v in zip(q0, v0, strict=True)]
        return (np.ascontiguousarray(np.stack([p[0] for p in pairs])),
                np.ascontiguousarray(np.stack([p[1] for p in pairs])))
    return np.ascontiguousarray(q0, dtype=float).copy(), np.ascontiguousarray(v0, dtype=float).copy()
