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

   (e_k and the envelope also hold the friction terms of rule 3, and the envelope their
   stiction term: :class:`DiagnosisParams`, ``coulomb_tolerance``.)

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
     **free swing** when the delivered torque |ȳ| < ``torque_min`` + min(``k_free`` |φ̄|, H)
     (the belief term H widens it, at most to what a gain k_free delivers); **stuck** when ȳ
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
   *excited* quiet periods, |φ| ≥ ``command_min`` and |e| < α_k|φ| + r₀ (the envelope,
   its friction terms included, without the CUSUM margin and the stiction term); a
   failed quiet test resets the count; periods without a command neither count nor reset
   (a joint commanded no torque, e.g. one made passive by the accommodation, cannot be
   certified healthy).  The baseline then re-learns.

8. **Confirmation, probe, give-back** (issue 19: passive only while sure): a lost class
   (free swing, stuck, locked) is acted on only once a second, disjoint window of
   ``confirm_window`` gives a lost class too *and the joint's encoder reading changed
   during that window* (:meth:`Diagnoser.actionable`; a milder class there replaces it;
   a reading bitwise constant over the window is what a frozen encoder reads, so the
   residuals are no evidence of a lost actuator); until then a free swing is a *suspect*
   (:meth:`Diagnoser.suspects`).  A confirmed lost joint is commanded the probe
   A sin(2π t / ``probe_period``) (:meth:`Diagnoser.probe`), and each review window
   keeps it lost only if it is sure: κ + 2 se(κ) < ``k_back`` with the probe exciting
   the window, or, for a lock, the joint still not moving, or, unexcited, the unexcited
   rules repeating the class.  Any other window (the probe delivered, a fit too noisy,
   a probe too small to excite) gives it back (class partial loss, rule 7 clears it; a
   lasting fault is re-detected).  A free-swinging or stuck joint whose window, one
   probe period long already, says with confidence that the probe is delivered
   (κ − 2 se(κ) ≥ ``k_back``) is given back then, without waiting for the window's end
   (a fault that ends).

9. **Sensor faults** (:class:`~dsmc_pin.sensor_check.SensorCheck`, :meth:`Diagnoser.check_sensors`, run before
   the controller): a jump of the observer's innovation that no torque can cause is the
   sensor; the reading is replaced by the prediction, classified (bias: compensated;
   frozen: dead reckoning; noise: de-weighted), and the scenario's actuator diagnosis is
   suspended meanwhile (codes 7–11).  It needs the controller's one-period predictions
   (``q_pred``, ``v_pred`` in the ``diag`` given to :meth:`Diagnoser.step`; the engine
   takes them from the DSMC's state); without them the check never fires.  A reading
   bitwise constant for longer than the encoder's white noise makes plausible (P < 1e-9
   for a joint standing at the middle of a count) is frozen whatever the prediction, and
   so is a noisy measured velocity constant for ``frozen_time``; a burst of noise is
   also told by its whiteness (consecutive increments of the innovation
   anti-correlated, where a torque's effect is smooth).  A sensor fault drops
   the alarms raised on the scenario's other joints within ``sensor_hold`` before it.

10. **Watchdog** (issue 19: verify every reconfiguration): while lost classes are acted
    on in a scenario, a joint still controlled whose tracking error stays beyond
    max(``watch_factor`` × its peak before, that peak + ``watch_floor``) for
    ``watch_time`` reverts the reconfiguration (every
    lost joint given back as a partial loss) and vetoes acting on lost classes there for
    ``watch_veto`` (:meth:`Diagnoser.step`'s ``e_track``, the engine's reference minus
    reading).

11. **Isolation holds** (issue 19: passive only while sure): the isolation of rule 5
    separates at most ``max_alarmed`` faulty joints at once.  When more joints of a
    scenario are alarmed, at least one alarm is the coupling's, not a fault's: the
    evidence does not isolate, so the reconfiguration is reverted as by rule 10 and no
    lost class is acted on there while they stand (and ``watch_veto`` after).

Rule 3's baseline also fits the friction the model may lack (ĉ F[tanh(v/v_c)] + d̂ F[v]),
and rule 6's lock needs the reference to move (``v_ref``).  docs/diagnosis.md, "Doing
no harm", gives the measurements behind each.

Codes per joint: :data:`CODES` (6 = ``detected``: alarm raised, class not decided yet;
7–11 the sensor check's).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import NamedTuple

import numpy as np

from .errors import DimensionError, ParameterError

# (the sensor codes were defined here before the sensor check had its module: all still importable from here)
from .sensor_check import (  # noqa: F401
    ENC_BIAS,
    ENC_FROZEN,
    ENC_NOISE,
    SENSOR_CODES,
    SENSOR_NAMES,
    SENSOR_SUSPECT,
    VEL_FAULT,
    ChannelState,
    SensorCheck,
)

__all__ = ["CODES", "CODE_OF", "DiagnosisParams", "DiagnosisState", "Diagnoser", "events", "attribute", "run_offline"]

#: Classification code per joint.  0–5 are the classes; 6 means an alarm whose class is
#: not decided yet (so that a recorded code history also holds the detection time).
CODES = {0: "healthy", 1: "partial_loss", 2: "free_swing", 3: "locked", 4: "stuck", 5: "bias", 6: "detected"}
CODE_OF = {name: code for code, name in CODES.items()}
HEALTHY, PARTIAL, FREE, LOCKED, STUCK, BIAS, DETECTED = range(7)
#: The classes that make a joint passive (free swing, stuck) or locked in the model.
LOST = (FREE, LOCKED, STUCK)
#: Sensor-fault codes 7–11 (:mod:`dsmc_pin.sensor_check`).
CODES.update(SENSOR_NAMES)
CODE_OF.update({name: code for code, name in CODES.items()})


def _table(classes) -> np.ndarray:
    t = np.zeros(max(CODES) + 1, dtype=bool)
    t[list(classes)] = True
    return t


_LOST_T, _PASSIVE_T, _MILD_T = _table(LOST), _table((FREE, STUCK)), _table((PARTIAL, BIAS))


def is_lost(code) -> np.ndarray:
    """``code ∈ LOST`` elementwise, for an array of :data:`CODES` values (a table lookup:
    ``np.isin`` costs about 25 µs a call on a (B, n) array, and the stage makes a dozen a
    period)."""
    return _LOST_T[np.asarray(code, dtype=np.intp)]


def _positive(name, v):
    """A finite number > 0 (the default rule of a :class:`DiagnosisParams` field)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not bool(np.isfinite(v)) or v <= 0:
        raise ParameterError(f"{name} must be a finite number > 0, got {v!r}")
    return v


def _whole(v, minimum: int) -> bool:
    return bool(not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, np.integer)) and v >= minimum)


def _latency(name, v):
    """Whole control periods >= 0, one for all scenarios or one per scenario (a tuple)."""
    vals = list(v) if isinstance(v, (tuple, list, np.ndarray)) else [v]
    if not vals or not all(_whole(x, 0) for x in vals):
        raise ParameterError(f"{name} must be a whole number of control periods >= 0 (or one per scenario), "
                             f"got {v!r}")
    return tuple(int(x) for x in vals) if isinstance(v, (list, np.ndarray)) else v


def _joints(name, v):
    if not _whole(v, 1):
        raise ParameterError(f"{name} must be a whole number of joints >= 1, got {v!r}")
    return v


#: the fields of DiagnosisParams that are not a finite number > 0, and their rule
_PARAM_CHECKS = {"latency": _latency, "max_alarmed": _joints}


@dataclass(frozen=True)
class DiagnosisParams:
    """Thresholds of :class:`Diagnoser` (module doc, rules 1–11).  Scalars, the same for
    every joint; every one must be finite and > 0 (``latency``: an integer >= 0;
    ``max_alarmed``: an integer >= 1), else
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
    confirm_window : a class that makes a joint passive or locked (free swing, stuck,
        locked) is acted on only once a second, disjoint window of this length, s, gives
        a class of the same kind (0.1: the first window starts 20 ms after the alarm,
        while the controller's k̂ and its observer are still answering the fault; a
        partial loss k = 0.3 read there as stuck, κ = 0.11, reads κ ≈ 0.3 100 ms later).
    k_back : a passive or locked joint stays so only while each review window (its probe
        as the excitation) reads κ + 2 se(κ) < k_back; any other window gives it back
        (do no harm: passive only while sure).  0.15 = k_free, the classes' own bound:
        through the probe, κ of a passive joint reads low (a Panda joint at k = 0.3, made
        passive, read κ = 0.10-0.18 in nine windows, se 0.02, the link falling under the
        model's 15 % mass error), so a bound above k_free kept it passive to the end;
        a free-swinging link at 10 rad/s leaves se 0.063 (κ + 2 se = 0.13).
    probe_torque, probe_fraction, probe_period : a joint made passive or locked is
        commanded a sinusoid of amplitude A = min(probe_torque, probe_fraction · u_max)
        (N·m; 5 N·m, 25 % of the joint's limit) and period probe_period (s; 0.2), so that
        rule 7 can tell whether its actuator delivers torque again (a dead, stuck or
        locked actuator delivers none of it: no effect; a working one moves its link by
        about A / (J ω²) ≈ 0.01 rad on the paper's arm).  A free-swinging or stuck joint
        whose window, one probe_period long already, reads κ − 2 se(κ) >= k_back is given
        back then, not at the review window's end (off when probe_period >= review_window).
    observer_bandwidth : ω_o of the controller's kinematic observer, rad/s (150: the
        DSMC's; the simulator passes the controller's own), for the sensor check's bound.
    sensor_tau : time constant of the sensor check's learnt innovation statistics, s (1.0).
    suspect_time : after an impossible jump the reading is replaced by the prediction
        for this long, s, while its class is decided (0.02: 20 periods, four time
        constants of a drive's 200 rad/s velocity filter, whose output the jump spoils);
        also how long a noise burst must last, and its calm before it ends.
    frozen_time : a reading bitwise constant for this long, s, while implausible (a
        noisy sensor, or a measured velocity says the joint moves) and the prediction
        has moved away, is frozen (0.03: P(30 equal readings) < 1e-9 for white noise
        of std >= Δ/4).
    sensor_hold : after a sensor fault ends, no new actuator alarm in the scenario for
        this long, s (0.3: the estimator's and the baseline's memory of the spoilt
        readings, 2-3 time constants of the residual's 1/K_O and the observer).
    sensor_speed : the sensor check's jump test is valid below this joint speed, rad/s
        (10: above it, in a runaway, the one-period prediction's own error reaches the
        bound; the paper's reference peaks at π rad/s).
    coulomb_tolerance, viscous_tolerance, friction_velocity : the joint friction the model
        may lack, c (N·m) and d (N·m·s/rad): r ≈ −F[c tanh(q̇/v_c) + d q̇], v_c =
        friction_velocity (rad/s).  The baseline fits ĉ ∈ [−c, 0] and d̂ ∈ [−d, 0] with
        ε̂ and β̂; before it is known, and while another joint of the scenario is
        alarmed (the fitted friction is not extrapolated to the speeds a fault causes),
        the envelope widens by c |F[tanh(v/v_c)]| + d |F[v]| instead.  Near a reversal
        the plant's Coulomb transition may be sharper than tanh(v/v_c), or the joint
        sticks: the *detection* envelope (rule 4, not rule 7's quiet test) widens by
        |ĉ| (1 − |F[tanh(v/v_c)]|) with the friction fitted, c (1 − |F[tanh(v/v_c)]|)
        without: |ĉ| or c at v = 0, nothing at speed.  So a lock at rest under a command
        below (r₀ + c) / (1 − α), 3.4 N·m with the defaults, is not told from stiction
        where the fit is not used (tests/test_diagnosis_stiction.py).
        (2.0, 1.0: the benchmark's unknown friction; 0.05 rad/s: smoother than the
        plant's 0.01, since v is the measured, noisy velocity; measured, Coulomb 1 N·m
        and viscous 0.5 N·m·s/rad on a fault-free paper arm, paper-realistic sensors,
        made 4 alarms in 6 s without the friction terms, none with them; the reversal
        term: fault-free runs of campaigns/generalisation-diag.toml with an alarm 3/37
        before, 1/37 with it, a Panda joint sticking 40 ms at a reversal among them.)
    watch_factor, watch_floor, watch_time, watch_tau, watch_veto : the watchdog of a
        reconfiguration (rule 10): while lost classes are acted on, a joint still
        controlled beyond max(watch_factor × its error's peak before, that peak +
        watch_floor rad) for watch_time s reverts the scenario's reconfiguration, and no
        lost class is acted on there for watch_veto s.  The peak decays with time constant
        watch_tau s while nothing is acted on.  (5, 0.1, 0.5, 1.0, 3.0: Results 3's
        reconfigurations peak at 3.4× (free swing, joint1 0.111 rad after 0.033) and 5.6×
        (lock, joint2 0.303 after 0.054) but for less than 0.5 s.)
    max_alarmed : the most alarmed joints of one scenario whose lost classes are acted on
        (rule 11; 2: a fault and one more, as in the benchmark's double faults).  Measured
        on the 300 samples of campaigns/generalisation-diag.toml before the rule: the 22
        runs with 3 or more alarmed joints had 8 of the 22 samples the diagnosis harmed
        against the plain DSMC and none of the 18 it won; with the rule, 17 harmed.
        It never fires on a two-joint arm (max_alarmed >= 2).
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
    confirm_window: float = 0.1
    k_back: float = 0.15
    probe_torque: float = 5.0
    probe_fraction: float = 0.25
    probe_period: float = 0.2
    observer_bandwidth: float = 150.0
    sensor_tau: float = 1.0
    suspect_time: float = 0.02
    frozen_time: float = 0.03
    sensor_hold: float = 0.3
    sensor_speed: float = 10.0
    coulomb_tolerance: float = 2.0
    viscous_tolerance: float = 1.0
    friction_velocity: float = 0.05
    watch_factor: float = 5.0
    watch_floor: float = 0.1
    watch_time: float = 0.5
    watch_tau: float = 1.0
    watch_veto: float = 3.0
    max_alarmed: int = 2

    def __post_init__(self):
        for f in fields(self):
            check = _PARAM_CHECKS.get(f.name, _positive)
            object.__setattr__(self, f.name, check(f"DiagnosisParams.{f.name}", getattr(self, f.name)))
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
    base: np.ndarray          # (B, n, 20) baseline normal equations (forgetting): Σw x xᵀ, Σw x r, x = (φ, 1, f_c, f_v)
    learned: np.ndarray       # healthy periods the baseline has learned from
    alarm: np.ndarray         # bool: alarm raised and not cleared
    detected_at: np.ndarray   # time of the alarm, s (nan: none)
    classified_at: np.ndarray  # time of the classification, s (nan: none)
    code: np.ndarray          # int classification code (CODES)
    since: np.ndarray         # periods since the alarm
    anchor: np.ndarray        # (B, n, 2) φ and y at the window's start (its filters' start)
    sums: np.ndarray          # (B, n, 9) window sums: N, Σc², Σφ̂c, Σφ̂², Σcŷ, Σφ̂ŷ, Σŷ², Σv², Σv_ref²
    quiet: np.ndarray         # excited quiet periods counted towards clearing
    fit: np.ndarray           # (B, n, 2) latest window fit (k̃/k₀, b̃): decision, review or early look
    w_hist: np.ndarray        # (max L + 1, B, n) the controller's belief (k̂ − 1) u_c, newest last, N·m
    w: np.ndarray             # F[(k̂ − 1) u_c], N·m
    w_lp: np.ndarray          # its slow part (time constant belief_tau), N·m
    w_hold: np.ndarray        # decaying peak of |w − w_lp| while k̂ swings, N·m
    k_slow: np.ndarray        # k̂'s slow part (time constant belief_tau)
    fric: np.ndarray          # (B, n, 2) the friction regressors F[tanh(v/v_c)], F[v]
    confirmed: np.ndarray     # bool: a lost class (free swing, stuck, locked) confirmed by a second window
    check_q: ChannelState     # the sensor check of the encoders (SensorCheck)
    check_v: ChannelState     # ... and of measured velocities
    sensor: np.ndarray        # (B, n) int sensor-fault code (0: none; sensor_check.SENSOR_CODES)
    sensor_hold: np.ndarray   # (B, 1) periods left without new actuator alarms after one
    e_peak: np.ndarray        # decaying peak of the tracking error |e| while nothing is acted on (rule 10), rad
    e_over: np.ndarray        # periods the tracking error has been beyond the watchdog's bound
    veto: np.ndarray          # (B, 1) periods left in which no lost class is acted on (rules 10, 11)


class Diagnoser:
    """The diagnosis stage (module doc).  Holds constants only; the state is explicit."""

    CODES = CODES

    def __init__(self, params: DiagnosisParams, n: int, B: int, period: float, u_max: np.ndarray | None = None,
                 sensors: dict | None = None):
        if not isinstance(params, DiagnosisParams):
            raise ParameterError(f"params must be a DiagnosisParams, got {type(params).__name__}")
        for name, v in (("n", n), ("B", B)):
            if not _whole(v, 1):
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
        self.confirm_n = max(self.min_n, int(round(params.confirm_window / T)))
        # a passive joint's review may end early, after one whole probe period (rule 8)
        self.early_n = min(self.review_n, max(self.min_n, int(round(params.probe_period / T))))
        lim = np.full((self.B, self.n), np.inf) if self.u_max is None else self.u_max
        #: amplitude of the probe a passive or locked joint is commanded, N·m (B, n)
        self.probe_amplitude = np.minimum(params.probe_torque, params.probe_fraction * lim)
        self.lam_b = float(np.exp(-T / params.baseline_tau))
        self.base_n = int(round(params.baseline_time / T))
        self.n_corr = 1.0 / (1.0 - self.a)
        self.b_belief = float(np.exp(-T / params.belief_tau))
        self.sensor_hold_n = int(round(params.sensor_hold / T))
        self.b_watch = float(np.exp(-T / params.watch_tau))
        self.watch_n = max(1, int(round(params.watch_time / T)))
        self.veto_n = max(1, int(round(params.watch_veto / T)))
        # the sensor check (SensorCheck): a_max (B, n) rad/s², the encoders' count Δ and white
        # noise (B, n), whether the velocity is measured (B,) and its noise (B, n)
        sn = dict(sensors or {})
        full = lambda x, d: np.broadcast_to(np.asarray(sn.get(x, d), dtype=float), (self.B, self.n)).copy()  # noqa: E731
        self.check = SensorCheck(T, full("a_max", np.inf), params.observer_bandwidth, full("q_step", 0.0),
                                 full("q_white", 0.0), np.broadcast_to(np.asarray(sn.get("v_measured", True)),
                                                                       (self.B,)).copy(),
                                 full("v_white", 0.0), params)

    def initial_state(self) -> DiagnosisState:
        B, n, p = self.B, self.n, self.params
        cq, cv = self.check.initial(B, n)
        z = np.zeros((B, n))
        nan = np.full((B, n), np.nan)
        return DiagnosisState(0, np.zeros((self.hist_len, B, n)), z, z, np.full((B, n), p.sigma_min ** 2), z,
                              np.zeros((B, n, 20)), z, np.zeros((B, n), dtype=bool), nan, nan.copy(),
                              np.zeros((B, n), dtype=np.int64), z, np.zeros((B, n, 2)), np.zeros((B, n, 9)), z,
                              np.full((B, n, 2), np.nan), np.zeros((self.hist_len, B, n)), z, z, z, np.ones((B, n)),
                              np.zeros((B, n, 2)), np.zeros((B, n), dtype=bool), cq, cv,
                              np.zeros((B, n), dtype=np.int64), np.zeros((B, 1)), np.zeros((B, n)), np.zeros((B, n)),
                              np.zeros((B, 1)))

    def check_sensors(self, state: DiagnosisState, t: float, q_meas, v_meas):
        """The sensor check (:class:`SensorCheck`), once per period *before* the
        controller: returns (state, the positions and velocities the controller should
        use (B, n)): the readings, with a detected offset removed, or the controller's own
        prediction where a reading is not to be trusted (the accommodation of a sensor
        fault).  The predictions are those of the controller's last diagnostics (stored
        by :meth:`step`)."""
        q = self._arr("q_meas", q_meas)
        v = self._arr("v_meas", v_meas)
        cq, cv, q_use, v_use, code = self.check.step(state.check_q, state.check_v, state.k, q, v)
        return state._replace(check_q=cq, check_v=cv, sensor=code), q_use, v_use

    def step(self, state: DiagnosisState, t: float, u_cmd, v_meas, diag: dict,
             v_ref=None, e_track=None) -> tuple[DiagnosisState, np.ndarray]:
        """One control period at time t (s): the new state and the code (B, n) of every
        joint (:data:`CODES`; module doc, rules 1–7).

        u_cmd : (B, n) the command after saturation, N·m (what the actuator was asked for).
        v_meas : (B, n) the measured velocity, rad/s (non-finite values count as 0).
        diag : the controller's diagnostics; ``"residual"`` ((B, n), N·m) is required,
            ``"k_var"`` (the variance of its k̂) and ``"k_hat"`` (its k̂, for the belief
            term, rule 1b) are used when present.
        v_ref : (B, n) the reference velocity, rad/s, or None: a lock is a joint that does
            not move *although it is asked to* (rule 6).
        e_track : (B, n) the tracking error the controller sees (reference − reading), rad,
            or None: the watchdog of rule 10 (none without it).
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
        # 3. baseline of the healthy joint: r ≈ ε̂ φ + β̂ + ĉ f_c + d̂ f_v (the model error and
        # the friction the model lacks, learned), f_c = F[tanh(v/v_c)], f_v = F[v]
        fric = self.a * state.fric + (1.0 - self.a) * np.stack([np.tanh(v / p.friction_velocity), v], axis=-1)
        eps, beta, cf, known = self._baseline(state.base, state.learned)
        # isolation guard: while another joint of the scenario is alarmed (its fault moves
        # the whole arm), this joint is tested with the wide, unlearned tolerance, friction
        # included: the friction fitted at the healthy arm's speeds is not extrapolated to
        # the speeds another joint's fault causes (measured: joint1 locked at 3 s, joint2's
        # fitted friction raised a false "bias" alarm at 3.48 s; none with the envelope)
        others = (state.alarm.sum(axis=1, keepdims=True) - state.alarm) > 0
        wide = ~known | others
        friction = np.where(~wide, cf[..., 0] * fric[..., 0] + cf[..., 1] * fric[..., 1], 0.0)
        pred = np.where(known, eps * phi + beta, 0.0) + friction
        tol = np.where(wide, p.mass_tolerance, p.fit_tolerance)
        envelope = tol * np.abs(phi) + p.torque_tolerance + np.where(
            wide, p.coulomb_tolerance * np.abs(fric[..., 0]) + p.viscous_tolerance * np.abs(fric[..., 1]), 0.0)
        # the stiction term, for detection only: near a reversal the plant's Coulomb
        # transition may be sharper than tanh(v/v_c) (or the joint sticks), so the
        # detection envelope widens by |ĉ| (1 − |F[tanh(v/v_c)]|), what a sharper
        # transition of the same sign adds (|ĉ| at v = 0, nothing at speed; a joint
        # sticking against the filtered sign can exceed it); c, the tolerance, where the
        # fit is not used.  Not in rule 7's quiet test: a probed lock at rest on a light
        # joint (probe A = 3 N·m) would read quiet inside it and be cleared
        stiction = np.where(wide, p.coulomb_tolerance, np.abs(cf[..., 0])) * np.maximum(1.0 - np.abs(fric[..., 0]), 0.0)
        e = r - pred
        # 4. detection (5. isolation: one test per joint)
        zk = (np.abs(e) - envelope - stiction - w_hold) / sigma
        g = np.maximum(0.0, state.g + zk - p.cusum_drift)
        if t < p.warmup:
            g = np.zeros_like(g)
        learn = ~state.alarm & (t >= p.warmup)
        x = np.stack([phi, np.ones_like(phi), fric[..., 0], fric[..., 1]], axis=-1)
        obs_b = np.concatenate([(x[..., :, None] * x[..., None, :]).reshape(x.shape[:-1] + (16,)), x * r[..., None]],
                               axis=-1)
        base = np.where(learn[..., None], self.lam_b * state.base + obs_b, state.base)
        learned = np.where(learn, state.learned + 1.0, state.learned)
        k0 = np.where(known, 1.0 + eps, 1.0)
        # a sensor fault in the scenario: no new alarm until sensor_hold after it (below)
        sensor = state.sensor
        hold = np.where((sensor > 0).any(axis=1, keepdims=True), float(self.sensor_hold_n),
                        np.maximum(state.sensor_hold - 1.0, 0.0))
        g = np.where(hold > 0, 0.0, g)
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
            # (the delivered torque as the residual sees it: the friction fitted while healthy
            # is not subtracted, since it would be extrapolated to the speeds of a fault;
            # tried, on the 300 samples of campaigns/generalisation-diag.toml: 2 more runs
            # left a healthy joint passive, and one more sample was harmed)
            vr2 = np.full_like(v, np.inf) if v_ref is None else np.asarray(v_ref, dtype=float) ** 2
            obs = np.stack([np.ones_like(y), c * c, ph * c, ph * ph, c * yh, ph * yh, yh * yh, v * v, vr2], axis=-1)
            sums = np.where((alarm & (since >= self.settle_n))[..., None], sums + obs, sums)
            # the encoder reading changed during the current window (a reading bitwise
            # constant over it may be a frozen encoder: rule 8's gate)
            alive = state.check_q.const_n < sums[..., 0]
            code, classified_at, fit, confirmed, restart = self._classify(
                sums, code, alarm, classified_at, fit=fit, k0=k0, k_var=k_var, t=t, w_hold=w_hold,
                confirmed=state.confirmed, alive=alive)
            if restart.any():          # a window restarts after each review, decision or confirmation
                sums = np.where(restart[..., None], 0.0, sums)
                anchor = np.where(restart[..., None], np.stack([phi, y], axis=-1), anchor)
            # 7. return to healthy: excited quiet periods count, a failed quiet test resets;
            # a probed joint (passive or locked) counts from 0.6 of its probe's amplitude
            probed = confirmed & is_lost(code)
            excited = np.abs(phi) >= np.where(probed, np.minimum(p.command_min, 0.6 * self.probe_amplitude),
                                              p.command_min)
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
                confirmed = confirmed & ~cleared
            quiet = np.where(alarm, quiet, 0.0)
        else:
            confirmed = state.confirmed
        # a sensor fault in a scenario: the residuals are no evidence of an actuator fault
        # (the faulty reading enters every joint's momentum through M(q) and β), so no new
        # alarm is raised there until ``sensor_hold`` after it ends, and the faulty joint's
        # own alarm is dropped
        if sensor.any():
            # the faulty joint's alarm, and those raised on the scenario's other joints
            # within sensor_hold before (the faulty reading raised them through M(q), β)
            bad = (sensor > 0) | ((sensor > 0).any(axis=1, keepdims=True) & alarm
                                  & (t - np.where(np.isnan(detected_at), -np.inf, detected_at) <= p.sensor_hold))
            alarm, g, confirmed = alarm & ~bad, np.where(bad, 0.0, g), confirmed & ~bad
            code = np.where(bad, HEALTHY, code)
            detected_at = np.where(bad, np.nan, detected_at)
            classified_at = np.where(bad, np.nan, classified_at)
            quiet, sums = np.where(bad, 0.0, quiet), np.where(bad[..., None], 0.0, sums)
        # 10. the watchdog of the reconfiguration: while lost classes are acted on in a
        # scenario, a joint still controlled whose tracking error stays beyond
        # max(watch_factor × its peak before, that peak + watch_floor) for watch_time says
        # the reconfiguration made things worse: every lost joint of the scenario is given
        # back (a partial loss for the estimator) and no lost class is acted on there for
        # watch_veto (the case behind it: a Panda shoulder with an intermittent loss, made
        # passive, and all seven joints 3-340 rad off within 3 s; the DSMC without the
        # diagnosis 0.97 rad; the watchdog's revert comes too late to save that one)
        e_peak, e_over, veto = state.e_peak, state.e_over, np.maximum(state.veto - 1.0, 0.0)
        acting = confirmed & is_lost(code)
        if e_track is not None:
            e_track = self._arr("e_track", e_track)
            ea = np.abs(np.where(np.isfinite(e_track), e_track, 0.0))
            scn = acting.any(axis=1, keepdims=True)
            e_peak = np.where(scn, e_peak, np.maximum(ea, self.b_watch * e_peak))
            over = scn & ~acting & (ea > np.maximum(p.watch_factor * e_peak, e_peak + p.watch_floor))
            e_over = np.where(over, e_over + 1.0, 0.0)
            # (a new alarm on another joint is not a reason: tried, it reverted a true lock
            # whose coupled joint alarmed 24 ms after acting, and the lock's sample failed)
            worse = (e_over >= self.watch_n).any(axis=1, keepdims=True) & acting.any(axis=1, keepdims=True)
            if worse.any():
                code, confirmed, veto = self._revert(worse, code, confirmed, veto)
                e_over = np.where(worse, 0.0, e_over)
        # 11. isolation: more alarmed joints than the isolation separates revert and veto
        spread = alarm.sum(axis=1, keepdims=True) > p.max_alarmed
        if spread.any():
            code, confirmed, veto = self._revert(spread, code, confirmed, veto)
        # (while vetoed, a lost class is not confirmed: actionable() reads it as detected)
        confirmed = confirmed & ~(veto > 0)
        cq, cv = state.check_q, state.check_v
        if "q_pred" in diag:
            cq = cq._replace(pred=self._arr("diag['q_pred']", diag["q_pred"]).copy())
        if "v_pred" in diag:
            cv = cv._replace(pred=self._arr("diag['v_pred']", diag["v_pred"]).copy())
        new = DiagnosisState(state.k + 1, u_hist, phi, r_bar, sigma2, g, base, learned, alarm, detected_at,
                             classified_at,
                             code, since, anchor, sums, quiet, fit, w_hist, wb, w_lp, w_hold, k_slow, fric, confirmed,
                             cq, cv, sensor, hold, e_peak, e_over, veto)
        return new, np.where(sensor > 0, sensor, code)

    def actionable(self, state: DiagnosisState) -> np.ndarray:
        """The codes an accommodation may act on (B, n): a lost class (free swing, stuck,
        locked) only once confirmed (``confirm_window``), ``detected`` until then; a
        sensor-fault code where the sensor check reports one (the controller then holds
        its estimator: its residuals are no evidence)."""
        code = np.where(is_lost(state.code) & ~state.confirmed, DETECTED, state.code)
        return np.where(state.sensor > 0, state.sensor, code)

    def suspects(self, state: DiagnosisState) -> np.ndarray:
        """(B, n) bool: the joints classified free-swinging whose class is not confirmed
        yet: an accommodation may already treat them, in the other joints' law, as the
        hypothesis says (delivering no torque).  Measured, paper-realistic, joint2 free
        at 10 s: joint1's peak 0.115 rad without this, the confirmation costing 0.1 s of
        the wrong coupling torque.  Tried and rejected: the others' law using the torque
        the residual says the joint delivers, from the alarm on (a locked joint1 left
        joint2 at 1.5 rad) or from the first class on (joint1's peak 0.32 rad): while the
        observer answers a fault, that estimate reads +90 N·m against a −100 N·m command."""
        return state.alarm & (state.code == FREE) & ~state.confirmed & (state.sensor == 0)

    def probe(self, state: DiagnosisState, t: float) -> np.ndarray:
        """The probe command (B, n), N·m, for the joints whose confirmed lost class makes
        them passive or locked: A sin(2π t / ``probe_period``) (t = k T, s); 0 elsewhere.
        A sinusoid, not a square wave: its largest step per period, 2π A T / period
        (0.16 N·m at 1 ms), keeps the reconfiguration bumpless."""
        p = self.params
        wave = np.sin(2.0 * np.pi * t / p.probe_period)
        return np.where(is_lost(state.code) & state.confirmed, wave * self.probe_amplitude, 0.0)

    def _revert(self, scenarios, code, confirmed, veto):
        """Rules 10 and 11: in the scenarios selected ((B, 1) bool), every lost class acted
        on is given back (a partial loss for the estimator, unconfirmed) and no lost class
        is acted on for ``watch_veto``.  Returns (code, confirmed, veto)."""
        undo = scenarios & confirmed & is_lost(code)
        return (np.where(undo, PARTIAL, code), confirmed & ~undo,
                np.where(scenarios, float(self.veto_n), veto))

    def _baseline(self, base, learned):
        """ε̂, β̂, (ĉ, d̂) of r ≈ ε̂ φ + β̂ + ĉ f_c + d̂ f_v from the baseline's normal
        equations (a ridge of 1e-9 of their trace keeps a still joint's friction columns
        solvable), each clipped to its tolerance, and where they are known."""
        p = self.params
        A = base[..., :16].reshape(base.shape[:-1] + (4, 4))
        bv = base[..., 16:]
        W = np.where(A[..., 1, 1] > 0, A[..., 1, 1], 1.0)
        m_phi = A[..., 0, 1] / W
        var = A[..., 0, 0] / W - m_phi * m_phi
        known = (learned >= self.base_n) & (var >= p.command_min ** 2)
        if not known.any():
            z = np.zeros(learned.shape)
            return z, z, np.zeros(learned.shape + (2,)), known
        ridge = 1e-9 * np.trace(A, axis1=-2, axis2=-1)[..., None, None] * np.eye(4) + 1e-12 * np.eye(4)
        theta = np.linalg.solve(A + ridge, bv[..., None])[..., 0]
        # the friction coefficients within their bounds (friction opposes motion: <= 0),
        # then ε̂, β̂ re-fitted with them fixed (so that a clipped friction term does not
        # leave the others fitted to a combination that no longer holds)
        cf = np.stack([np.clip(theta[..., 2], -p.coulomb_tolerance, 0.0),
                       np.clip(theta[..., 3], -p.viscous_tolerance, 0.0)], axis=-1)
        rhs = bv[..., :2] - np.einsum("...ij,...j->...i", A[..., :2, 2:], cf)
        ab = np.linalg.solve(A[..., :2, :2] + ridge[..., :2, :2], rhs[..., None])[..., 0]
        eps = np.where(known, np.clip(ab[..., 0], -p.mass_tolerance, p.mass_tolerance), 0.0)
        beta = np.where(known, np.clip(ab[..., 1], -p.torque_tolerance, p.torque_tolerance), 0.0)
        return eps, beta, np.where(known[..., None], cf, 0.0), known

    def _classify(self, sums, code, alarm, classified_at, *, fit, k0, k_var, t, w_hold, confirmed, alive):
        """Rule 6 on the window sums: for alarmed joints not classified yet, the
        confirmation of a lost class, and the review of classified ones.  Returns (code,
        classified_at, fit, confirmed, the joints whose window restarts)."""
        p = self.params
        N = sums[..., 0]
        first = alarm & (code == DETECTED) & (N >= self.min_n)
        confirm = alarm & is_lost(code) & ~confirmed & (N >= self.confirm_n)
        review = alarm & (code != DETECTED) & ~confirm & (confirmed | ~is_lost(code)) & (N >= self.review_n)
        # a probed passive joint (free swing, stuck) whose window, one probe period long
        # already, says with confidence that the probe is delivered (κ − 2 se(κ) ≥ k_back)
        # is given back then, not at the review window's end (a fault that ends)
        early = alarm & confirmed & _PASSIVE_T[code] & ~review & (N >= self.early_n)
        pending = first | review | confirm | early
        if not pending.any():
            return code, classified_at, fit, confirmed, review
        Ns = np.maximum(N, 1.0)
        Scc, Spc, Spp, Scy, Spy = (sums[..., i] for i in range(1, 6))
        Scc_ = np.where(Scc > 0, Scc, 1.0)
        # least squares of ŷ on (φ̂, c); var_phi: the part of φ̂ that c does not explain
        det = Spp * Scc - Spc * Spc
        var_phi = np.maximum(det / Scc_, 0.0) / Ns
        rms_v = np.sqrt(np.maximum(sums[..., 7] / Ns, 0.0))
        sd_phi = np.sqrt(var_phi)
        # a probed joint's window is excited by its probe (sd A/√2) when A is below the
        # general threshold's √2
        probed = confirmed & is_lost(code)
        excited = sd_phi >= np.where(probed, np.minimum(p.excitation, 0.5 * self.probe_amplitude), p.excitation)
        det_ = np.where(excited, det, 1.0)
        k_fit = np.where(excited, (Spy * Scc - Spc * Scy) / det_, np.nan)
        b_fit = np.where(excited, (Spp * Scy - Spc * Spy) / det_, np.nan)
        # the slope's standard error, the residual noise being correlated over n_corr periods
        rss = np.maximum(sums[..., 6] - k_fit * Spy - b_fit * Scy, 0.0)
        se_k = np.sqrt(rss / np.maximum(Ns - 2.0, 1.0) * self.n_corr / (Ns * np.where(excited, var_phi, 1.0)))
        excited_sd = excited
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
        # (while the controller's k̂ swings, the residual reads its belief F[(k̂ − 1) u] before
        # the truth: a free swing's ȳ reads 5-8 N·m for 60 ms against a −100 N·m command; so
        # the bound widens by the belief term H, at most to what a gain k_free delivers)
        slack = np.minimum(p.k_free * np.abs(m_phi), w_hold)
        new = np.where(commanded & (np.abs(m_y) < p.torque_min + slack), FREE, new)
        # a delivered torque opposite to a held command: no gain k >= 0 delivers it, and a
        # bias would have to exceed |φ̄| + |ȳ|; the constant ȳ is the smaller explanation.
        # Beyond the belief term: the observer's correction overshoots after the command
        # jumps (a free swing's ȳ reads −10 N·m for 30 ms after a 20 → 100 N·m jump)
        new = np.where(commanded & (np.abs(m_y) >= p.torque_min + w_hold) & (m_y * m_phi < 0.0), STUCK, new)
        # a lock: the joint does not move although it is asked to (the reference moves by
        # more than 5 v_lock RMS over the window; a still reference decides nothing)
        rms_ref = np.sqrt(np.maximum(sums[..., 8] / Ns, 0.0))
        new = np.where((rms_v < p.v_lock) & (rms_ref >= 5.0 * p.v_lock), LOCKED, new)
        decided = first & (new != DETECTED)
        # a review only escalates: a partial loss or a bias that has become a free swing,
        # a stuck actuator or a lock (a drift of k to 0); never back to a milder class
        worse = review & _MILD_T[code] & is_lost(new)
        # a lost class is acted on once a second, disjoint window agrees; a window that
        # reads a milder class (a partial loss, a bias) replaces it; an undecided one waits
        # (only while the joint's encoder shows life: a reading constant over the window
        # is what a frozen encoder reads, so the evidence is no evidence of a lost actuator)
        conf_ok = confirm & is_lost(new) & alive
        conf_no = confirm & _MILD_T[new]
        # a passive or locked joint stays so only while its review window, the probe as
        # the excitation, says with confidence that no torque is delivered (κ + 2 se(κ) <
        # k_back, κ's upper bound below the class's own k_free); otherwise (the probe
        # delivered, a fit too noisy to tell, a probe too small to excite) it is given
        # back: a partial loss (or a bias) for the estimator, cleared by rule 7 once
        # quiet, re-detected if the fault is still there
        # (a lock's evidence is its stillness, not κ: through a lock the probe's fit is
        # no fit, κ reading −10 to 1.3 with b̃ to −1000 N·m on Results 3's joint1; it
        # stays locked while the review window says it does not move)
        # (without the probe's excitation, e.g. no accommodation and a command held at a
        # limit, the unexcited rules' class is the evidence: it stays while they repeat it)
        sure = (excited_sd & (k_rel + 2.0 * se_k < p.k_back)) | ((code == LOCKED) & (new == LOCKED)) \
            | (~excited_sd & (new == code))
        back = (review & confirmed & is_lost(code) & ~sure) \
            | (early & excited_sd & (k_rel - 2.0 * se_k >= p.k_back))
        code = np.where(decided | worse | conf_no, new, code)
        code = np.where(back, np.where((k_rel >= p.k_partial) & big_b, BIAS, PARTIAL), code)
        classified_at = np.where(decided, t, classified_at)
        confirmed = np.where(conf_ok, True, np.where(decided | worse | conf_no | back, False, confirmed))
        restart = review | back | (decided & is_lost(new)) | worse | conf_ok | conf_no \
            | (confirm & (N >= self.review_n))
        return code, classified_at, fit, confirmed, restart

    def _arr(self, name, x) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.shape != (self.B, self.n):
            raise DimensionError(f"Diagnoser: {name} must have shape (B, n) = ({self.B}, {self.n}), "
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
            decided = np.flatnonzero((seg != DETECTED) & (seg != SENSOR_SUSPECT))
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
