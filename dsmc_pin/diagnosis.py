"""Fault detection, isolation and classification beside the controller (one stage).

The diagnosis stage runs once per control period, after the controller, on (B, n)
arrays.  It reads only what the loop already has: the command after saturation u_c
(N·m), the measured velocity v_m (rad/s) and the controller's diagnostics, above all the
generalized-momentum residual of the DSMC (:mod:`dsmc_pin.controllers.dsmc`),

    r = F[(k − 1) u_c + b],    F: first-order filter of pole a = 1 − K_O T,

which is, per joint, the torque the momentum balance says was *not* delivered as the
model expected, seen through the observer's filter F.  Everything below is per joint i,
per scenario; T is the control period (s), k the period index.  docs/diagnosis.md
gives the measured delays.

1. **Regressor** (the command through the residual's own filter, N·m)::

       φ_k = a φ_{k−1} + (1 − a) u_{c, k−1−L}

   (L: the sensors' latency in periods, paired as the DSMC pairs them).
   y = r + φ = F[k u_c + b] is then the *delivered* torque seen through F (the issue's
   "r + F[τ_cmd]", not τ_cmd + r).

1b. **The controller's belief** (N·m).  The DSMC takes its momentum on the kinematic
   observer's state, which predicts the motion of the torque the controller *believes*
   it delivers, k̂ u_c + b̂; the measurements correct it only after 10–30 ms.  A fast
   change of k̂ therefore shows in r as F[(k̂ − 1) u_c] before r returns to the truth
   F[(k − 1) u_c + b] (measured: the DSMC's k̂ swinging from 1.5 to 0.15 in
   12 ms at a zero crossing of the command, with a model 10 % heavier; its command
   pulsed to 33 N·m and r read −12.5 N·m where F[(k̂ − 1) u] = −13.8 N·m and the model
   error explains −1.6).  With the controller's ``k_hat`` in its diagnostics::

       w_k = a w_{k−1} + (1 − a) [(k̂ − 1) u_c]_{k−1−L}     (paired as φ)
       w̄_k ← w̄ + (1 − λ_w)(w_k − w̄),   λ_w = exp(−T / belief_tau)   (its slow part)
       k̄_k ← k̄ + (1 − λ_w)(k̂_k − k̄)                                (k̂'s slow part)
       H_k = max(|w_k − w̄_k| · [|k̂_k − k̄_k| ≥ k_swing], λ_w H_{k−1})   (N·m)

   Only a *swing* of k̂ counts: a fault's first effect on the residual also moves k̂
   (a +3 N·m bias on joint1 at 70 N·m moves it by 0.07 within 20 ms, as the DSMC reads
   part of the bias as a gain), and counting that belief would hide the fault (measured
   with every change counted: that bias detected after 0.40 s and read as a free swing,
   a −6 N·m bias at 3.0 s missed).

   H, the decaying peak of the belief's fast part, is added to the detection envelope
   (rule 4) and to the torque a stuck rule must exceed (rule 6).  A belief that has
   settled (a loss the controller has learned, k̂ = k) adds nothing: H decays within a
   few ``belief_tau``, so a real fault is not hidden.  Without ``k_hat``, H = 0.  b̂ is
   left out: it moves fast only after the residual has (it tracks it), and with it H
   delayed the detection of a +3 N·m bias on joint2 from 16 to 71 ms (measured; with k̂
   alone 17 ms).

2. **Noise level** σ̂ (N·m): the fast part of the residual, d = r − r̄ with r̄ a running
   mean of time constant ``noise_tau_fast``; σ̂² ← (1 − w) σ̂² + w d² with
   w = max(T / ``noise_tau``, 1/(k + 1)) (a plain mean at the start), updated only while
   the joint is not alarmed and, after the warm-up, |d| < 4 σ̂ (a fault does not inflate
   it); never below ``sigma_min``.  The slow part of r (the external disturbance, the
   model error) is not noise: it is what the envelope below allows.

3. **Baseline** (the model error, learned while healthy): an exponentially weighted
   least-squares fit (time constant ``baseline_tau``) of r ≈ ε̂ φ + β̂ over the periods
   after the warm-up in which the joint is not alarmed, with |ε̂| ≤ α and |β̂| ≤ r₀.  It is
   *known* once it has learned for ``baseline_time`` seconds with std(φ) ≥
   ``command_min``.  A plant 10 % heavier than the model reads ε̂ ≈ −0.1 (r ≈ −0.1 F[u]).

4. **Detection**: a one-sided CUSUM of the part of the residual that the envelope does
   not explain, normalised by σ̂::

       e_k = r_k − (ε̂ φ_k + β̂)            (0 while the baseline is not known)
       z_k = (|e_k| − α_k |φ_k| − r₀ − H_k) / σ̂_k               (dimensionless)
       g_k = max(0, g_{k−1} + z_k − ν)                           (σ̂ · periods)
       alarm when g_k ≥ h  (g = 0 before ``warmup``)

   α_k = α (``mass_tolerance``) while the baseline is not known, so that a ±α relative
   error of the model's masses (r ≈ ±α F[u]) is inside the envelope from the first
   period on; once known, α_k = ``fit_tolerance`` (what the linear fit leaves).  The
   threshold grows with |u| in both cases.  r₀ (``torque_tolerance``, N·m) is the
   unmodelled torque tolerated at any command (external disturbance, friction).  ν
   (``cusum_drift``) and h (``cusum_threshold``) set the false-alarm rate and the delay:
   an excess of E σ̂ above the envelope alarms after about h / (E − ν) periods.  The
   detection time is the period at which g first reaches h.

5. **Isolation**: every joint has its own test, and the momentum residual is
   decoupled (a torque fault on joint j appears in r_j only), so the joint whose
   statistic crosses first is the faulty one.  While another joint of the same scenario
   is alarmed, a joint is tested with the wide α (its baseline no longer describes an
   arm that the fault moves differently): a second fault must be evident to be
   isolated.  Joints crossing in the same period are all reported.

6. **Classification**: from ``settle`` after the alarm (the residual's response to a
   torque step passes through F and the kinematic observer and overshoots for about
   20 ms), on the growing window W of periods since then, a least-squares fit of the
   delivered torque on the regressor with both filters restarted at the window's start,

       ŷ_m = k̃ φ̂_m + b̃ c_m,   φ̂_m = φ − aᵐ φ_s,  ŷ_m = y − aᵐ y_s,  c_m = 1 − aᵐ

   (m periods into the window; exact for a constant k and b: F's memory of the data
   before the window is removed).  The window is *excited* when the part of φ̂ that c
   does not explain has a standard deviation ≥ ``excitation`` N·m and the slope's
   standard error se(k̃) ≤ ``k_se``.  With k₀ = 1 + ε̂ the joint's gain before the alarm
   (1 while the baseline is not known) and κ = k̃ / k₀, decided once W holds
   ``min_window`` seconds, in this order (the last rule that applies wins):

   * if excited:
       - **free swing**: κ < ``k_free`` and |b̃| < ``torque_min`` (no torque delivered:
         y ≈ 0, r ≈ −φ);
       - **stuck**: κ < ``k_free`` and |b̃| ≥ ``torque_min`` (the delivered torque is a
         constant b̃ while the command varies);
       - **partial loss**: ``k_free`` ≤ κ < ``k_partial``, and, when the controller
         reports its Kalman variance, k_var < ``k_var_settled`` (its k̂ has settled and
         can be used by the accommodation);
       - **bias**: κ ≥ ``k_partial`` and |b̃| ≥ ``torque_min`` (a constant offset while
         the gain is intact);
   * if not excited (e.g. the command held at one limit), with |φ̄| ≥ ``free_command``:
     **free swing** when the delivered torque |ȳ| < ``torque_min``; **stuck** when ȳ
     has the opposite sign of φ̄ and |ȳ| ≥ ``torque_min`` + H (no gain k ≥ 0 delivers a
     torque against the command, and a bias would have to exceed |φ̄| + |ȳ|: the
     constant ȳ is the smaller explanation; H keeps out the observer's overshoot after
     the command jumps, −10 N·m for 30 ms in a free swing whose command jumped from 20
     to 100 N·m); otherwise the class is not decidable yet (to a constant command of the
     same sign, a stuck torque and a loss deliver the same torque) and the code stays
     ``detected``;
   * **locked** (position fault), before all others: RMS(v_m) over W < ``v_lock`` rad/s
     — the joint does not move although the alarm says the commanded torque is not
     delivered as motion (it is lost in the lock).

   A stuck actuator at 0 N·m delivers no torque: it is reported as a free swing (the
   same physics).  Once decided, the class is reviewed on successive windows of
   ``review_window`` seconds and only escalated: a partial loss or a bias becomes a free
   swing, a stuck actuator or a lock when a review says so (a drift of k towards 0);
   otherwise it is kept until the joint returns to healthy.

7. **Return to healthy** (hysteresis): the alarm clears after ``clear_time`` seconds of
   *excited* quiet periods, |φ| ≥ ``command_min`` and |e| < α_k|φ| + r₀ (the envelope
   without the CUSUM margin); a failed quiet test resets the count; periods without a
   command neither count nor reset (a joint commanded no torque, e.g. one made passive
   by the accommodation, cannot be certified healthy).  The baseline then re-learns.

Codes per joint: :data:`CODES` (6 = ``detected``: alarm raised, class not decided yet).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import NamedTuple

import numpy as np

from .errors import DimensionError, ParameterError

__all__ = ["CODES", "CODE_OF", "DiagnosisParams", "DiagnosisState", "Diagnoser", "events", "attribute", "run_offline"]

#: Classification code per joint.  0–5 are the classes; 6 means an alarm whose class is
#: not decided yet (so that a recorded code history also holds the detection time).
CODES = {0: "healthy", 1: "partial_loss", 2: "free_swing", 3: "locked", 4: "stuck", 5: "bias", 6: "detected"}
CODE_OF = {name: code for code, name in CODES.items()}
HEALTHY, PARTIAL, FREE, LOCKED, STUCK, BIAS, DETECTED = range(7)


@dataclass(frozen=True)
class DiagnosisParams:
    """Thresholds of :class:`Diagnoser` (module doc, rules 1–7).  Scalars, the same for
    every joint; every one must be finite and > 0 (``latency``: an integer >= 0), else
    :class:`~dsmc_pin.errors.ParameterError` naming the key.  The defaults were set on
    the paper arm with the default DSMC (docs/diagnosis.md); why each:

    observer_gain : K_O of the residual's filter, 1/s (150: the DSMC's ``observer_gain``;
        pass the controller's own); K_O T < 1.
    latency : the sensors' latency in control periods, one integer or one per scenario
        (0; pass the sensors' latency, as the simulator tells the DSMC).
    mass_tolerance : α, the relative model error absorbed before the baseline is known,
        and the bound on |ε̂| (0.12: a ±10 % mass error gives |r| ≈ 0.1 |φ|, plus 2 % for
        the filter's lag and the non-uniform part of the error).
    fit_tolerance : α once the baseline is known (0.03: the linear fit leaves < 0.8 N·m
        of |r| on the paper arm with a ±10 % mass error).
    baseline_tau, baseline_time : forgetting time constant of the baseline fit and the
        time it learns before it is used, s (2.0, 1.0: a few periods of the reference).
    torque_tolerance : r₀, N·m, unmodelled torque tolerated at any command (1.0: twice
        the paper disturbance's 0.5 N·m amplitude, which r carries in full).
    cusum_drift : ν, in σ̂ (3: a healthy |e| inside the envelope does not drift up).
    cusum_threshold : h, in σ̂ · periods (20: a 10 σ̂ excess alarms in 3 periods).
    sigma_min : floor of σ̂, N·m (0.02: with ideal sensors σ̂ → 0 would make any excess
        over the envelope an instant alarm).
    noise_tau : time constant of σ̂, s (1.0).
    noise_tau_fast : time constant of r̄, s (0.02: longer than F's 1/K_O = 6.7 ms,
        shorter than the reference's motion).
    warmup : no alarm before this time, s (0.2: the residual and σ̂ start from zero and
        the controller's start-up transient saturates the command).
    settle : the classification window starts this long after the alarm, s (0.02:
        the residual's response to a torque step passes through F and the kinematic
        observer and overshoots for about 20 ms).
    min_window : shortest classification window, s (0.03).
    review_window : window of the review of a classified joint, s (0.5: long enough to be
        excited by the reference's motion, short enough to follow a drift of k).
    excitation : std of φ̂ (beyond c) that tells k from b, N·m (1.0: the slow
        disturbance drifts < 0.1 N·m in 50 ms, so it moves k̃ by < 0.1).
    k_se : largest standard error of k̃ for a decision (0.05, half the gap between
        k_partial and 1): se = s_e √(n_c / (N var φ̂)), s_e the fit's residual standard
        deviation, N the window's periods, n_c = 1/(K_O T) periods over which the
        residual's noise stays correlated.
    command_min : |φ| that counts as a command, N·m (3.0 = 3 r₀).
    free_command : without excitation, |φ̄| that must be commanded for "no torque
        delivered" to mean a free swing, N·m (10 = 5 torque_min: a bias cannot cancel it).
    k_free : κ = k̃/k₀ below which no gain is left (0.15; the DSMC floors k̂ at 0.05).
    k_partial : κ at or above which the gain is intact (0.9: a 10 % margin for the
        slope's estimation error).
    torque_min : smallest stuck torque or bias told from zero, N·m (2.0 = 2 r₀).
    k_var_settled : the controller's k_var below which its k̂ has settled (0.01).
    v_lock : RMS velocity below which a joint is locked, rad/s (0.02: a healthy joint
        reversing at more than 2.3 rad/s² exceeds it over a 30 ms window).
    clear_time : excited quiet time that returns an alarmed joint to healthy, s (0.5:
        longer than the zero crossings of the command during which a partial loss
        k = 0.5 hides inside the envelope, about 0.1 s on the paper reference).
    belief_tau : time constant of the belief's slow part and of its peak's decay, s
        (0.03: the kinematic observer corrects its prediction within 10–30 ms; the
        paper-fault losses are detected 12 and 17 ms after their onsets, as without the
        term; counting every change of k̂, k₁ = 0.6 took 22 ms).
    k_swing : |k̂ − k̄| from which the belief counts (0.3: 3× the 10 % model error, 4× the
        0.07 a small bias moves k̂; the false alarm's k̂ swung by 1.3).
    """

    observer_gain: float = 150.0
    latency: int | tuple[int, ...] = 0
    mass_tolerance: float = 0.12
    fit_tolerance: float = 0.03
    baseline_tau: float = 2.0
    baseline_time: float = 1.0
    torque_tolerance: float = 1.0
    cusum_drift: float = 3.0
    cusum_threshold: float = 20.0
    sigma_min: float = 0.02
    noise_tau: float = 1.0
    noise_tau_fast: float = 0.02
    warmup: float = 0.2
    settle: float = 0.02
    min_window: float = 0.03
    review_window: float = 0.5
    excitation: float = 1.0
    k_se: float = 0.05
    command_min: float = 3.0
    free_command: float = 10.0
    k_free: float = 0.15
    k_partial: float = 0.9
    torque_min: float = 2.0
    k_var_settled: float = 0.01
    v_lock: float = 0.02
    clear_time: float = 0.5
    belief_tau: float = 0.03
    k_swing: float = 0.3

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "latency":
                vals = list(v) if isinstance(v, (tuple, list, np.ndarray)) else [v]
                if not vals or any(isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x < 0
                                   for x in vals):
                    raise ParameterError(f"DiagnosisParams.latency must be a whole number of control periods "
                                         f">= 0 (or one per scenario), got {v!r}")
                if isinstance(v, (list, np.ndarray)):
                    object.__setattr__(self, "latency", tuple(int(x) for x in vals))
                continue
            ok = not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, float, np.integer, np.floating)) \
                and bool(np.isfinite(v)) and v > 0
            if not ok:
                raise ParameterError(f"DiagnosisParams.{f.name} must be a finite number > 0, got {v!r}")
        if self.k_free >= self.k_partial:
            raise ParameterError(f"DiagnosisParams.k_free ({self.k_free!r}) must be below k_partial "
                                 f"({self.k_partial!r})")

    def for_controller(self, controller, hardware=None) -> DiagnosisParams:
        """These parameters with the observer gain and the latency of the residual the
        controller reports (:meth:`~dsmc_pin.controllers.base.Controller.residual_filter`):
        the diagnosis must filter its regressor as the residual was filtered.  Unchanged
        for a controller that reports none (the run then says the diagnosis did not run)."""
        rf = controller.residual_filter()
        if rf is None:
            return self
        gain, latency = rf
        changes: dict = {}
        if gain != self.observer_gain:
            changes["observer_gain"] = float(gain)
        if latency != self.latency:
            changes["latency"] = int(latency)
        return replace(self, **changes) if changes else self


class DiagnosisState(NamedTuple):
    """Evolving state of :class:`Diagnoser`; arrays are (B, n) unless said otherwise."""

    k: int                    # periods seen
    u_hist: np.ndarray        # (max L + 1, B, n) commands after saturation, newest last, N·m
    phi: np.ndarray           # regressor F[u_c], N·m
    r_bar: np.ndarray         # running mean of r, N·m
    sigma2: np.ndarray        # σ̂², N·m²
    g: np.ndarray             # CUSUM statistic, σ̂ · periods
    base: np.ndarray          # (B, n, 5) baseline sums (forgetting): Σw, Σwφ, Σwr, Σwφ², Σwφr
    learned: np.ndarray       # healthy periods the baseline has learned from
    alarm: np.ndarray         # bool: alarm raised and not cleared
    detected_at: np.ndarray   # time of the alarm, s (nan: none)
    classified_at: np.ndarray  # time of the classification, s (nan: none)
    code: np.ndarray          # int classification code (CODES)
    since: np.ndarray         # periods since the alarm
    anchor: np.ndarray        # (B, n, 2) φ and y at the window's start (its filters' start)
    sums: np.ndarray          # (B, n, 8) window sums: N, Σc², Σφ̂c, Σφ̂², Σcŷ, Σφ̂ŷ, Σŷ², Σv²
    quiet: np.ndarray         # excited quiet periods counted towards clearing
    fit: np.ndarray           # (B, n, 2) last window fit (k̃/k₀, b̃), nan before one
    w_hist: np.ndarray        # (max L + 1, B, n) the controller's belief (k̂ − 1) u_c, newest last, N·m
    w: np.ndarray             # F[(k̂ − 1) u_c], N·m
    w_lp: np.ndarray          # its slow part (time constant belief_tau), N·m
    w_hold: np.ndarray        # decaying peak of |w − w_lp| while k̂ swings, N·m
    k_slow: np.ndarray        # k̂'s slow part (time constant belief_tau)


class Diagnoser:
    """The diagnosis stage (module doc).  Holds constants only; the state is explicit."""

    CODES = CODES

    def __init__(self, params: DiagnosisParams, n: int, B: int, period: float, u_max: np.ndarray | None = None):
        if not isinstance(params, DiagnosisParams):
            raise ParameterError(f"params must be a DiagnosisParams, got {type(params).__name__}")
        for name, v in (("n", n), ("B", B)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ParameterError(f"Diagnoser {name} must be a whole number >= 1, got {v!r}")
        T = float(period)
        if not (np.isfinite(T) and T > 0):
            raise ParameterError(f"Diagnoser period must be a finite number of seconds > 0, got {period!r}")
        if params.observer_gain * T >= 1.0:
            raise ParameterError(f"DiagnosisParams.observer_gain · period = {params.observer_gain * T:g} must be < 1")
        self.params, self.n, self.B, self.T = params, int(n), int(B), T
        lat = np.atleast_1d(np.asarray(params.latency, dtype=np.intp))
        if lat.shape not in ((1,), (self.B,)):
            raise ParameterError(f"DiagnosisParams.latency has {lat.shape[0]} values for B = {self.B} scenarios; "
                                 "give one, or one per scenario")
        lat = np.broadcast_to(lat, (self.B,))
        # row of the command history paired with each scenario's measurement: u_{k−1−L_b}
        self.hist_len = int(lat.max()) + 1
        self.hist_row = (self.hist_len - 1 - lat).astype(np.intp)
        self.hist_col = np.arange(self.B)
        # u_max is kept for callers (e.g. a saturation-aware accommodation); the rules
        # above use the command after saturation, so they need no limit.
        self.u_max = None if u_max is None else np.broadcast_to(np.asarray(u_max, dtype=float), (self.B, self.n))
        self.a = 1.0 - params.observer_gain * T
        self.b_fast = float(np.exp(-T / params.noise_tau_fast))
        self.w = min(1.0, T / params.noise_tau)
        self.min_n = max(2, int(round(params.min_window / T)))
        self.settle_n = int(round(params.settle / T))
        self.clear_n = max(1, int(round(params.clear_time / T)))
        self.review_n = max(self.min_n, int(round(params.review_window / T)))
        self.lam_b = float(np.exp(-T / params.baseline_tau))
        self.base_n = int(round(params.baseline_time / T))
        self.n_corr = 1.0 / (1.0 - self.a)
        self.b_belief = float(np.exp(-T / params.belief_tau))

    def initial_state(self) -> DiagnosisState:
        B, n, p = self.B, self.n, self.params
        z = np.zeros((B, n))
        nan = np.full((B, n), np.nan)
        return DiagnosisState(0, np.zeros((self.hist_len, B, n)), z, z, np.full((B, n), p.sigma_min ** 2), z,
                              np.zeros((B, n, 5)), z, np.zeros((B, n), dtype=bool), nan, nan.copy(),
                              np.zeros((B, n), dtype=np.int64), z, np.zeros((B, n, 2)), np.zeros((B, n, 8)), z,
                              np.full((B, n, 2), np.nan), np.zeros((self.hist_len, B, n)), z, z, z, np.ones((B, n)))

    def step(self, state: DiagnosisState, t: float, u_cmd, v_meas, diag: dict) -> tuple[DiagnosisState, np.ndarray]:
        """One control period at time t (s): the new state and the code (B, n) of every
        joint (:data:`CODES`; module doc, rules 1–7).

        u_cmd : (B, n) the command after saturation, N·m (what the actuator was asked for).
        v_meas : (B, n) the measured velocity, rad/s (non-finite values count as 0).
        diag : the controller's diagnostics; ``"residual"`` ((B, n), N·m) is required,
            ``"k_var"`` (the variance of its k̂) and ``"k_hat"`` (its k̂, for the belief
            term, rule 1b) are used when present.
        """
        p = self.params
        u = self._arr("u_cmd", u_cmd)
        v = self._arr("v_meas", v_meas)
        if "residual" not in diag:
            raise ParameterError(f"the controller's diagnostics have no 'residual' (keys: {sorted(diag)}); the "
                                 "diagnosis needs a momentum residual")
        r = self._arr("diag['residual']", diag["residual"])
        k_var = self._arr("diag['k_var']", diag["k_var"]) if "k_var" in diag else None
        r = np.where(np.isfinite(r), r, 0.0)
        v = np.where(np.isfinite(v), v, 0.0)

        # 1. regressor, paired with the command of the measurement's period
        phi = self.a * state.phi + (1.0 - self.a) * state.u_hist[self.hist_row, self.hist_col]
        u_hist = np.concatenate([state.u_hist[1:], u[None]])
        y = r + phi
        # 1b. the controller's belief: its observer predicted the motion of k̂ u_c (+ b̂), so
        # a fast change of k̂ shows in r before the measurements correct it
        if "k_hat" in diag:
            k_hat = self._arr("diag['k_hat']", diag["k_hat"])
            k_hat = np.where(np.isfinite(k_hat), k_hat, 1.0)
        else:
            k_hat = np.ones_like(u)
        belief = (k_hat - 1.0) * u
        k_slow = np.where(state.k == 0, k_hat, self.b_belief * state.k_slow + (1.0 - self.b_belief) * k_hat)
        # only a swing of k̂ (far more than a fault's first response moves it) counts
        swing = np.abs(k_hat - k_slow) >= p.k_swing
        wb = self.a * state.w + (1.0 - self.a) * state.w_hist[self.hist_row, self.hist_col]
        w_hist = np.concatenate([state.w_hist[1:], belief[None]])
        w_lp = self.b_belief * state.w_lp + (1.0 - self.b_belief) * wb
        w_hold = np.maximum(np.where(swing, np.abs(wb - w_lp), 0.0), self.b_belief * state.w_hold)
        # 2. noise level (healthy joints, gated)
        r_bar = self.b_fast * state.r_bar + (1.0 - self.b_fast) * r
        dev = r - r_bar
        sigma2 = state.sigma2
        # a plain running mean during the warm-up (no gate: σ̂ has not been learned), then
        # an exponential one of time constant noise_tau, gated
        w = max(self.w, 1.0 / (state.k + 1.0))
        upd = ~state.alarm & ((dev * dev < 16.0 * sigma2) | (t < p.warmup))
        sigma2 = np.where(upd, (1.0 - w) * sigma2 + w * dev * dev, sigma2)
        sigma2 = np.maximum(sigma2, p.sigma_min ** 2)
        sigma = np.sqrt(sigma2)
        # 3. baseline of the healthy joint: r ≈ ε̂ φ + β̂ (the model error, learned)
        eps, beta, known = self._baseline(state.base, state.learned)
        pred = np.where(known, eps * phi + beta, 0.0)
        # isolation guard: while another joint of the scenario is alarmed (its fault moves
        # the whole arm), this joint is tested with the wide, unlearned tolerance
        others = (state.alarm.sum(axis=1, keepdims=True) - state.alarm) > 0
        tol = np.where(known & ~others, p.fit_tolerance, p.mass_tolerance)
        envelope = tol * np.abs(phi) + p.torque_tolerance
        e = r - pred
        # 4. detection (5. isolation: one test per joint)
        zk = (np.abs(e) - envelope - w_hold) / sigma
        g = np.maximum(0.0, state.g + zk - p.cusum_drift)
        if t < p.warmup:
            g = np.zeros_like(g)
        learn = ~state.alarm & (t >= p.warmup)
        obs_b = np.stack([np.ones_like(r), phi, r, phi * phi, phi * r], axis=-1)
        base = np.where(learn[..., None], self.lam_b * state.base + obs_b, state.base)
        learned = np.where(learn, state.learned + 1.0, state.learned)
        k0 = np.where(known, 1.0 + eps, 1.0)
        new_alarm = ~state.alarm & (g >= p.cusum_threshold)
        alarm = state.alarm | new_alarm
        detected_at = np.where(new_alarm, t, state.detected_at)
        code = np.where(new_alarm, DETECTED, state.code)
        since, anchor, sums, quiet = state.since, state.anchor, state.sums, state.quiet
        classified_at, fit = state.classified_at, state.fit
        if alarm.any():
            since = np.where(new_alarm, 0.0, np.where(alarm, since + 1.0, 0.0))
            # 6. classification window, from `settle` after the alarm: both filters restarted
            # at its start, φ̂ = φ − aᵐ φ_s, ŷ = y − aᵐ y_s, c = 1 − aᵐ (m periods into it)
            start = alarm & (since == self.settle_n)
            sums = np.where(start[..., None], 0.0, sums)
            anchor = np.where(start[..., None], np.stack([phi, y], axis=-1), anchor)
            am = self.a ** sums[..., 0]
            ph, yh, c = phi - am * anchor[..., 0], y - am * anchor[..., 1], 1.0 - am
            obs = np.stack([np.ones_like(y), c * c, ph * c, ph * ph, c * yh, ph * yh, yh * yh, v * v], axis=-1)
            sums = np.where((alarm & (since >= self.settle_n))[..., None], sums + obs, sums)
            code, classified_at, fit, review = self._classify(sums, code, alarm, classified_at, fit=fit, k0=k0,
                                                              k_var=k_var, t=t, w_hold=w_hold)
            if review.any():           # a classified joint's window restarts after each review
                sums = np.where(review[..., None], 0.0, sums)
                anchor = np.where(review[..., None], np.stack([phi, y], axis=-1), anchor)
            # 7. return to healthy: excited quiet periods count, a failed quiet test resets
            excited = np.abs(phi) >= p.command_min
            quiet_ok = np.abs(e) < envelope
            quiet = np.where(alarm & excited, np.where(quiet_ok, quiet + 1.0, 0.0), quiet)
            cleared = alarm & (quiet >= self.clear_n)
            if cleared.any():
                alarm = alarm & ~cleared
                code = np.where(cleared, HEALTHY, code)
                g = np.where(cleared, 0.0, g)
                since = np.where(cleared, 0.0, since)
                detected_at = np.where(cleared, np.nan, detected_at)
                classified_at = np.where(cleared, np.nan, classified_at)
                fit = np.where(cleared[..., None], np.nan, fit)
                sums = np.where(cleared[..., None], 0.0, sums)
                base = np.where(cleared[..., None], 0.0, base)       # the baseline re-learns
                learned = np.where(cleared, 0.0, learned)
            quiet = np.where(alarm, quiet, 0.0)
        new = DiagnosisState(state.k + 1, u_hist, phi, r_bar, sigma2, g, base, learned, alarm, detected_at,
                             classified_at,
                             code, since, anchor, sums, quiet, fit, w_hist, wb, w_lp, w_hold, k_slow)
        return new, code.copy()

    def _baseline(self, base, learned):
        """ε̂, β̂ of r ≈ ε̂ φ + β̂ from the baseline sums, and where they are known."""
        p = self.params
        W = np.where(base[..., 0] > 0, base[..., 0], 1.0)
        m_phi, m_r = base[..., 1] / W, base[..., 2] / W
        var = base[..., 3] / W - m_phi * m_phi
        known = (learned >= self.base_n) & (var >= p.command_min ** 2)
        eps = np.where(known, (base[..., 4] / W - m_phi * m_r) / np.where(known, var, 1.0), 0.0)
        eps = np.clip(eps, -p.mass_tolerance, p.mass_tolerance)
        beta = np.clip(m_r - eps * m_phi, -p.torque_tolerance, p.torque_tolerance)
        return eps, np.where(known, beta, 0.0), known

    def _classify(self, sums, code, alarm, classified_at, *, fit, k0, k_var, t, w_hold):
        """Rule 6 on the window sums: for alarmed joints not classified yet, and the review
        of classified ones (returns the joints reviewed, whose window restarts)."""
        p = self.params
        N = sums[..., 0]
        first = alarm & (code == DETECTED) & (N >= self.min_n)
        review = alarm & (code != DETECTED) & (N >= self.review_n)
        pending = first | review
        if not pending.any():
            return code, classified_at, fit, review
        Ns = np.maximum(N, 1.0)
        Scc, Spc, Spp, Scy, Spy = (sums[..., i] for i in range(1, 6))
        Scc_ = np.where(Scc > 0, Scc, 1.0)
        # least squares of ŷ on (φ̂, c); var_phi: the part of φ̂ that c does not explain
        det = Spp * Scc - Spc * Spc
        var_phi = np.maximum(det / Scc_, 0.0) / Ns
        rms_v = np.sqrt(np.maximum(sums[..., 7] / Ns, 0.0))
        sd_phi = np.sqrt(var_phi)
        excited = sd_phi >= p.excitation
        det_ = np.where(excited, det, 1.0)
        k_fit = np.where(excited, (Spy * Scc - Spc * Scy) / det_, np.nan)
        b_fit = np.where(excited, (Spp * Scy - Spc * Spy) / det_, np.nan)
        # the slope's standard error, the residual noise being correlated over n_corr periods
        rss = np.maximum(sums[..., 6] - k_fit * Spy - b_fit * Scy, 0.0)
        se_k = np.sqrt(rss / np.maximum(Ns - 2.0, 1.0) * self.n_corr / (Ns * np.where(excited, var_phi, 1.0)))
        excited = excited & (se_k <= p.k_se)
        # without excitation only the delivered torque m_y and the command m_phi are known
        m_y, m_phi = Scy / Scc_, Spc / Scc_
        k_rel = k_fit / np.where(k0 > 0, k0, 1.0)
        fit = np.where(pending[..., None], np.stack([k_rel, b_fit], axis=-1), fit)
        settled = np.ones_like(pending) if k_var is None else (k_var < p.k_var_settled)
        big_b = np.abs(b_fit) >= p.torque_min
        lost = k_rel < p.k_free
        new = np.full(code.shape, DETECTED)
        new = np.where(excited & lost & ~big_b, FREE, new)
        new = np.where(excited & lost & big_b, STUCK, new)
        new = np.where(excited & ~lost & (k_rel < p.k_partial) & settled, PARTIAL, new)
        new = np.where(excited & (k_rel >= p.k_partial) & big_b, BIAS, new)
        commanded = ~excited & (np.abs(m_phi) >= p.free_command)
        new = np.where(commanded & (np.abs(m_y) < p.torque_min), FREE, new)
        # a delivered torque opposite to a held command: no gain k >= 0 delivers it, and a
        # bias would have to exceed |φ̄| + |ȳ|; the constant ȳ is the smaller explanation.
        # Beyond the belief term: the observer's correction overshoots after the command
        # jumps (a free swing's ȳ reads −10 N·m for 30 ms after a 20 → 100 N·m jump)
        new = np.where(commanded & (np.abs(m_y) >= p.torque_min + w_hold) & (m_y * m_phi < 0.0), STUCK, new)
        new = np.where(rms_v < p.v_lock, LOCKED, new)
        decided = first & (new != DETECTED)
        # a review only escalates: a partial loss or a bias that has become a free swing,
        # a stuck actuator or a lock (a drift of k to 0); never back to a milder class
        worse = review & np.isin(code, (PARTIAL, BIAS)) & np.isin(new, (FREE, STUCK, LOCKED))
        code = np.where(decided | worse, new, code)
        classified_at = np.where(decided, t, classified_at)
        return code, classified_at, fit, review

    def _arr(self, name, x) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.shape != (self.B, self.n):
            raise DimensionError(f"Diagnoser.step: {name} must have shape (B, n) = ({self.B}, {self.n}), "
                                 f"got {a.shape}")
        return a


def run_offline(diagnoser: Diagnoser, t, u_cmd, v_meas, diag: dict) -> np.ndarray:
    """Run ``diagnoser`` over recorded histories of one scenario: t (T,), u_cmd and
    v_meas (T, n), diag a dict of (T, n) arrays; returns the code history (T, n).

    The same per-period calls the loop makes (B = 1)."""
    if diagnoser.B != 1:
        raise ParameterError(f"run_offline replays one scenario: build the Diagnoser with B = 1, not {diagnoser.B}")
    t = np.asarray(t, dtype=float)
    s = diagnoser.initial_state()
    out = np.zeros((t.shape[0], diagnoser.n), dtype=np.int64)
    keys = [k for k in ("residual", "k_hat", "k_var", "d_hat") if k in diag]
    for i in range(t.shape[0]):
        s, c = diagnoser.step(s, float(t[i]), u_cmd[i][None], v_meas[i][None], {k: diag[k][i][None] for k in keys})
        out[i] = c[0]
    return out


def events(t, codes, joint_names=None) -> list[dict]:
    """The decisions in a recorded code history: t (T,) s, codes (T, n) int (CODES).

    One dict per detection, in time order (joints crossing in the same period by
    joint index): ``{"t": time of the classification (or of the detection while it
    was not classified), "joint": i, "joint_name": ..., "classified_as": the first class
    ("detected" if never classified), "detected_at": s, "cleared_at": s or None,
    "final_class": the class at the end of the detection, "reclassified": [(t, class),
    ...] the escalations after the first class}``.
    A detection is a change from code 0 to any other code; it ends when the code
    returns to 0.
    """
    t = np.asarray(t, dtype=float)
    c = np.asarray(codes)
    if c.ndim != 2 or c.shape[0] != t.shape[0]:
        raise DimensionError(f"events: codes must be (T, n) with T = len(t) = {t.shape[0]}, got {c.shape}")
    bad = set(np.unique(c).tolist()) - set(CODES)
    if bad:
        raise ParameterError(f"events: unknown codes {sorted(bad)}; valid: {CODES}")
    out = []
    T, n = c.shape
    for i in range(n):
        col = c[:, i]
        k = 0
        while k < T:
            if col[k] == HEALTHY:
                k += 1
                continue
            start = k
            end = start
            while end < T and col[end] != HEALTHY:
                end += 1
            seg = col[start:end]
            decided = np.flatnonzero(seg != DETECTED)
            kc = start + int(decided[0]) if decided.size else start
            changes = [k for k in range(kc + 1, end) if col[k] != col[k - 1]] if decided.size else []
            ev = {"t": float(t[kc]), "joint": i,
                  "classified_as": CODES[int(col[kc])] if decided.size else "detected",
                  "detected_at": float(t[start]), "cleared_at": float(t[end]) if end < T else None,
                  "final_class": CODES[int(col[end - 1])],
                  "reclassified": [(float(t[k]), CODES[int(col[k])]) for k in changes]}
            if joint_names is not None:
                ev["joint_name"] = str(joint_names[i])
            out.append(ev)
            k = end
    out.sort(key=lambda e: (e["detected_at"], e["joint"]))
    return out


def attribute(evs: list[dict], fault_list, joint_names=None) -> dict:
    """Match the decisions of :func:`events` to the faults of a run, for ``metrics.json``.

    ``fault_list``: the run's faults resolved to joint indices (objects with ``joint``,
    ``onset`` and ``end``, s).  Faults are taken in onset order; each gets the earliest
    unmatched decision detected at or after its onset (and before its end, if any) on
    its own joint, else — a wrong isolation — the earliest unmatched decision on another
    joint detected before the next fault's onset.  Returns ``{"faults": [{"detected_at",
    "isolated_joint", "isolated_joint_name", "classified_as", "classified_at",
    "delay"} or all None per fault, in the order given], "false_alarms": the number of
    decisions matched to no fault, "false_alarm_times": their detection times}``.
    """
    order = sorted(range(len(fault_list)), key=lambda i: float(fault_list[i].onset))
    used: set[int] = set()
    rows: list[dict | None] = [None] * len(fault_list)
    for pos, i in enumerate(order):
        f = fault_list[i]
        onset = float(f.onset)
        end = np.inf if getattr(f, "end", None) is None else float(f.end)
        nxt = float(fault_list[order[pos + 1]].onset) if pos + 1 < len(order) else np.inf
        cand = [k for k, e in enumerate(evs) if k not in used and onset <= e["detected_at"] < end]
        own = [k for k in cand if int(evs[k]["joint"]) == int(f.joint)]
        other = [k for k in cand if evs[k]["detected_at"] < nxt]
        pick = own[0] if own else (other[0] if other else None)
        if pick is None:
            rows[i] = {"detected_at": None, "isolated_joint": None, "isolated_joint_name": None,
                       "classified_as": None, "classified_at": None, "delay": None}
            continue
        used.add(pick)
        e = evs[pick]
        j = int(e["joint"])
        rows[i] = {"detected_at": e["detected_at"], "isolated_joint": j,
                   "isolated_joint_name": None if joint_names is None else str(joint_names[j]),
                   "classified_as": e["classified_as"],
                   "classified_at": None if e["classified_as"] == "detected" else e["t"],
                   "delay": e["detected_at"] - onset}
    false = [e["detected_at"] for k, e in enumerate(evs) if k not in used]
    return {"faults": rows, "false_alarms": len(false), "false_alarm_times": false}
