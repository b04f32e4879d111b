"""The diagnosis's sensor check: sensor faults told from actuator faults by analytical
redundancy (issue 19 §1).

The controller's kinematic observer predicts, every period, the next measurement
from the acceleration it commanded (``q_pred``, ``v_pred`` in the DSMC's
diagnostics); the momentum residual says which torque was delivered.  An actuator
fault changes the delivered torque by at most Δτ (the torque range, 2 u_max), so it
changes the acceleration by at most a_max = max_q Σ_j |M⁻¹(q)_ij| 2 u_max,j (the two
largest terms: two faults at once), and the second difference of the observer's
position innovation ν = q_m − q_pred by at most

    |d²ν_k| = |ν_k − 2 ν_{k−1} + ν_{k−2}| <= a_max T²

in one period (the acceleration's own change within it; the observer's correction
terms are smooth: measured, free swing, lock, stuck, bias, partial losses and the
paper's disturbance give max |d²ν| <= 1.9e-4 rad against a_max T² = 1.1e-3 on the
paper arm's joint2); a measured velocity's innovation by a_max T.  A jump beyond
G = that bound + 6 σ of d²ν's normal level cannot come from a torque: it is the
sensor.  Per joint and channel (the encoder; the velocity
sensor when velocity is measured):

* **suspect**: from the jump on, the reading is replaced by the prediction for
  ``suspect_time``; then, from the window's innovations (mean m, std s):
  **bias** if s <= max(3 σ_ν, G) and |m| > max(G, 6 σ_ν): the offset m is subtracted
  from then on (a second jump, the bias ending, moves it back; within G of 0 the code
  clears); **frozen** if the raw reading did not change over the window and a
  constant reading is implausible (the sensor's white noise >= Δ/4, Δ its count, or a
  measured velocity says the joint moves); **noise** if s > 3 σ_ν; else a glitch;
* **frozen** (also without a jump: the raw reading constant for ``frozen_time``
  while implausible and the innovation beyond G + 6 σ_ν, or constant for n periods whatever
  the innovation, n = log(1e-9) / log(erf(Δ / (2√2 σ))) with σ the encoder's white
  noise: a live encoder standing at the middle of a count keeps one reading for n
  periods with probability < 1e-9; 55 at σ = Δ/2, 446 at Δ/4, never without noise; a
  measured velocity, not quantised, after ``frozen_time`` when it has white noise):
  the prediction is used (dead reckoning) until the reading changes, which is then
  trusted again;
* **noise** (also without a jump: the fast variance of d²ν above 9 times its normal
  level for ``suspect_time``, and either beyond what a torque can do to it or, on the
  encoder's channel, white, consecutive increments of ν anti-correlated, ρ₁ < −1/4,
  where a torque's effect on ν is smooth, and no jump on any joint of the scenario
  in the last 10 suspect windows, which a lock's impulse would otherwise mimic):
  the reading is used with the weight (σ_d²² / fast variance of d²ν)^(1/4), within
  [0.1, 1] (the observer's gains scale about as the noise's std^(−1/2)), back to
  normal after ``suspect_time`` with the fast variance below 4 σ_d²².

With a differentiated velocity (a drive's), the velocity is made from the faulty
reading: while the position is replaced, so is the velocity.  A noise-free
quantised encoder that freezes, without a velocity sensor, reads what a locked joint
reads (a constant): not called frozen (the residual may call it locked).  σ_ν² and
the increments' variance are learnt while normal (time constant 1 s, floors from the
datasheet noise).  The actuator diagnosis of a joint with a sensor fault is
suspended (its residual is not evidence), and no actuator accommodation follows.

The per-period rule is one numba kernel over the (B, n) elements (:func:`_channel_rows`;
its numpy form, the package's until this module, with the fourth root taken the same
way, is the reference it is tested against bit for bit:
``tests/reference/sensor_check_numpy.py``); :class:`SensorCheck` holds the set-up
constants, checks what it is given and calls it.  (The observer's bandwidth, an argument
of :class:`SensorCheck`, is not used by the bound above.)  :mod:`dsmc_pin.diagnosis` runs it before the controller
(its rule 9).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .errors import DimensionError, ParameterError
from .jit import kernel

__all__ = ["ENC_BIAS", "ENC_FROZEN", "ENC_NOISE", "VEL_FAULT", "SENSOR_SUSPECT", "SENSOR_CODES", "SENSOR_NAMES",
           "ChannelState", "SensorCheck"]

#: erf elementwise (math.erf on arrays; needed at set-up only)
_erf = np.vectorize(math.erf, otypes=[float])

#: Sensor-fault codes: an offset in the encoder's reading, a frozen reading, a burst of
#: noise, a faulty (biased or frozen) measured velocity, and a reading under suspicion
#: whose type is not decided yet (the diagnosis's codes 7–11).
ENC_BIAS, ENC_FROZEN, ENC_NOISE, VEL_FAULT, SENSOR_SUSPECT = 7, 8, 9, 10, 11
SENSOR_CODES = (ENC_BIAS, ENC_FROZEN, ENC_NOISE, VEL_FAULT, SENSOR_SUSPECT)
SENSOR_NAMES = {ENC_BIAS: "encoder_bias", ENC_FROZEN: "encoder_frozen", ENC_NOISE: "encoder_noise",
                VEL_FAULT: "velocity_fault", SENSOR_SUSPECT: "sensor_suspect"}

#: Modes of a channel of the sensor check.
_NORMAL, _SUSPECT, _FROZEN, _NOISY = range(4)


class ChannelState(NamedTuple):
    """The sensor check's memory for one channel (positions or measured velocities), (B, n)."""

    mode: np.ndarray          # int: 0 normal, 1 suspect (reading replaced), 2 frozen, 3 noisy
    offset: np.ndarray        # the estimated offset of the reading (subtracted), rad or rad/s
    nu_prev: np.ndarray       # the innovation ν of the last period (offset removed)
    dnu_prev: np.ndarray      # its last one-period increment
    var_nu: np.ndarray        # slow variance of ν while normal
    var_d2: np.ndarray        # slow variance of its second difference d²ν while normal
    fast_d2: np.ndarray       # fast mean of (d²ν)² (noise bursts)
    fast_d1: np.ndarray       # fast mean of (dν)² ...
    fast_dd: np.ndarray       # ... and of dν_k dν_{k−1} (their ratio: −1/2 for white noise, → 1 for a smooth ν)
    calm_n: np.ndarray        # periods since a jump on any joint of the scenario
    n_run: np.ndarray         # periods in the current suspect window / noisy or calm run
    s1: np.ndarray            # suspect window: Σν, Σν²
    s2: np.ndarray
    impulse: np.ndarray       # bool: during the suspect window another joint showed a jump too
    last_raw: np.ndarray      # the raw reading of the last period
    const_n: np.ndarray       # periods the raw reading has been bitwise constant
    pred: np.ndarray          # the controller's prediction of this period's reading (nan: none)
    code: np.ndarray          # int: 0 none, else the sensor-fault code


def _channel_start(B, n, floor2) -> ChannelState:
    z = np.zeros((B, n))
    return ChannelState(np.zeros((B, n), dtype=np.int64), z, z, z, floor2.copy(), 6.0 * floor2, 6.0 * floor2,
                        2.0 * floor2, z, z.copy(), z, z, z, np.zeros((B, n), dtype=bool), np.full((B, n), np.nan), z,
                        np.full((B, n), np.nan), np.zeros((B, n), dtype=np.int64))


# ---------------------------------------------------------------------------- the per-period rule
@kernel
def _mx(a, b):
    """np.maximum of two floats (NaN if either is)."""
    if a != a or b != b:
        return a + b
    return a if a >= b else b


@kernel
def _innovation(c, raw, k, d2p, b, i):
    """The innovation of element (b, i) and whether it jumped beyond what a torque can do."""
    r, p = raw[b, i], c.pred[b, i]
    have = np.isfinite(p) and np.isfinite(r) and k > 1
    pred = p if have else r
    nu = r - c.offset[b, i] - pred if have else 0.0
    dnu = nu - c.nu_prev[b, i]
    d2 = dnu - c.dnu_prev[b, i]
    sd_nu, sd_d2 = math.sqrt(c.var_nu[b, i]), math.sqrt(c.var_d2[b, i])
    bound = d2p + 6.0 * sd_d2                       # what any torque (and the noise) can do to d²ν
    return have, pred, nu, dnu, d2, sd_nu, sd_d2, bound, have and abs(d2) > bound


@kernel
def _channel_rows(c, new, raw, k, d2_base, fast, floor2, implausible, active, w_slow, w_fast, suspect_n,  # noqa: C901
                  frozen_n, bias_code, frozen_code, noise_code, frozen_stat_n, whiteness, used, replaced):
    """One period of the sensor check on one channel (:class:`SensorCheck`), every (b, i).

    c : the channel's state (:class:`ChannelState`, c.pred the controller's prediction of
    this period's reading); raw : the reading (B, n).  Writes the new state into ``new``,
    the reading to use into ``used`` and where it was replaced by the prediction into
    ``replaced``.  d2_base : the bound on d²ν from a torque (B, n), infinite on the rows
    where ``fast`` (B,); ``active`` (B, n): the elements checked (elsewhere the state is
    kept and the reading used as it is).
    """
    B, n = raw.shape
    ws = max(w_slow, 1.0 / (k + 1.0))
    for b in range(B):
        # a jump on another joint of the scenario in the same period: a lock's impulse moves
        # the coupled joints too, a sensor's fault only its own reading
        n_over = 0
        for i in range(n):
            d2p = np.inf if fast[b] else d2_base[b, i]
            if _innovation(c, raw, k, d2p, b, i)[8]:
                n_over += 1
        for i in range(n):
            r = raw[b, i]
            if not active[b, i]:
                _keep(c, new, b, i)
                used[b, i], replaced[b, i] = r, False
                continue
            d2p = np.inf if fast[b] else d2_base[b, i]
            # the innovation again (a few flops): a kernel allocates no scratch to keep the first pass's
            have, pred, nu, dnu, d2, sd_nu, sd_d2, bound, over = _innovation(c, raw, k, d2p, b, i)
            elsewhere = n_over - (1 if over else 0) > 0
            const = r == c.last_raw[b, i]
            const_n = c.const_n[b, i] + 1.0 if const else 0.0
            mode, offset, count = c.mode[b, i], c.offset[b, i], c.n_run[b, i]
            s1, s2, code, impulse = c.s1[b, i], c.s2[b, i], c.code[b, i], c.impulse[b, i]
            var_d2_old = c.var_d2[b, i]
            normal = mode == _NORMAL and have
            jumped = normal and over
            far = abs(nu) > bound + 6.0 * sd_nu     # the prediction has moved away from the reading
            # frozen: constant for frozen_n periods while implausible with the prediction away,
            # or constant for frozen_stat_n periods, which a live sensor's noise makes improbable
            stuck_raw = normal and not jumped and ((const_n >= frozen_n and implausible[b, i] and far)
                                                   or const_n >= frozen_stat_n[b, i])
            fast_d2, fast_d1, fast_dd = c.fast_d2[b, i], c.fast_d1[b, i], c.fast_dd[b, i]
            if normal or mode == _NOISY:
                fast_d2 = (1.0 - w_fast) * fast_d2 + w_fast * d2 * d2
                fast_d1 = (1.0 - w_fast) * fast_d1 + w_fast * dnu * dnu
                fast_dd = (1.0 - w_fast) * fast_dd + w_fast * dnu * c.dnu_prev[b, i]
            # a burst of noise: the innovation's second differences far above their normal
            # level, either beyond what any torque can do to them (d2_phys), or *white*:
            # consecutive increments anti-correlated (ρ₁ = −1/2 for white noise) where the
            # innovation of a torque, integrated twice, is smooth (ρ₁ → 1); at a 5 ms period
            # d2_phys = a_max T² hid bursts of 3e-3 rad (measured: 1 of 11 noise bursts of the
            # benchmark classified) (not beyond sensor_speed, where d2_phys is infinite: the
            # one-period prediction's own error is not smooth there; measured, a passive Panda
            # link's spin read as white) (the encoder's channel only: a measured velocity's
            # innovation is white already, and the test read a fault-free Z1 wrist's velocity
            # as noisy) (and not within 10 suspect windows of a jump on any joint of the
            # scenario: a lock's impulse and the observer's answer to it read as white on the
            # locked joint)
            calm_n = 0.0 if n_over > 0 else c.calm_n[b, i] + 1.0
            white = whiteness and fast_dd < -0.25 * fast_d1 and np.isfinite(d2p) and calm_n > 10.0 * suspect_n
            hot = fast_d2 > 9.0 * var_d2_old and (fast_d2 > d2p * d2p or white)
            run = count + 1.0 if (normal and hot and not jumped) else (0.0 if normal else count)
            burst = normal and not jumped and run >= suspect_n
            count = 0.0 if (jumped or stuck_raw or burst) else run
            # a suspect reading is already a sensor fault (of a type decided at the window's end)
            if stuck_raw:
                mode, code = _FROZEN, frozen_code
            elif jumped:
                mode = _SUSPECT
                if code == 0:
                    code = SENSOR_SUSPECT
            elif burst:
                mode, code = _NOISY, noise_code
            if jumped:
                s1, s2, impulse = 0.0, 0.0, elsewhere
            # suspect: the reading is not used; its innovation is collected over the window
            resync = False
            if mode == _SUSPECT:
                s1, s2, count = s1 + nu, s2 + nu * nu, count + 1.0
                if count >= suspect_n:                  # the window's end: its class
                    m = s1 / max(count, 1.0)
                    sd = math.sqrt(_mx(s2 / max(count, 1.0) - m * m, 0.0))
                    frozen = const_n >= count and (implausible[b, i] or not impulse)
                    biased = not frozen and sd <= _mx(3.0 * sd_nu, bound) and abs(m) > _mx(bound, 6.0 * sd_nu)
                    noisy = not frozen and not biased and sd > 3.0 * sd_nu and not impulse
                    if biased:
                        offset, nu = offset + m, nu - m
                    # a glitch, or an offset back to ~0 (the bias ended), clears the code
                    mode = _FROZEN if frozen else (_NOISY if noisy else _NORMAL)
                    code = frozen_code if frozen else (noise_code if noisy else 0)
                    if biased and abs(offset) > bound:
                        code = bias_code
                    count, fast_d2, resync = 0.0, var_d2_old, not frozen
            # frozen: until the reading moves again, which is then trusted again (offset 0)
            if mode == _FROZEN and not const and have:
                mode, code, offset, nu, resync = _NORMAL, 0, 0.0, r - pred, True
            # noisy: the reading weighs var_d2 / fast_d2 (the Kalman gain for the larger
            # noise); normal again after suspect_n calm periods
            if mode == _NOISY:
                count = count + 1.0 if fast_d2 < 4.0 * var_d2_old else 0.0
                if count >= suspect_n:
                    mode, code, count = _NORMAL, 0, 0.0
            # the reading's weight: the observer's gains scale about as the noise's std^-1/2,
            # so (var_d2 / fast_d2)^(1/4), never below 0.1 (a 10× lower bandwidth, not dead
            # reckoning); the fourth root as two square roots, the same bits everywhere
            # (numpy's x ** 0.25 takes the CPU's SIMD power, which differs from libm's in the
            # last bit for about 5 % of arguments: measured here)
            w = math.sqrt(math.sqrt(var_d2_old / _mx(fast_d2, 1e-300)))
            w = w if w != w else min(max(w, 0.1), 1.0)
            rep = have and (mode == _SUSPECT or mode == _FROZEN)
            if rep:
                used[b, i] = pred
            elif have and mode == _NOISY:
                used[b, i] = pred + w * nu
            else:
                used[b, i] = r - offset
            replaced[b, i] = rep
            # normal statistics learn while normal and inside the bound (a plain mean at first)
            learn = mode == _NORMAL and have and not over and not resync
            var_nu, var_d2 = c.var_nu[b, i], var_d2_old
            if learn:
                var_nu = (1.0 - ws) * var_nu + ws * nu * nu
                var_d2 = (1.0 - ws) * var_d2 + ws * d2 * d2
            new.mode[b, i], new.offset[b, i], new.nu_prev[b, i] = mode, offset, 0.0 if rep else nu
            new.dnu_prev[b, i] = 0.0 if (rep or resync) else dnu
            new.var_nu[b, i], new.var_d2[b, i] = _mx(var_nu, floor2[b, i]), _mx(var_d2, 6.0 * floor2[b, i])
            new.fast_d2[b, i], new.fast_d1[b, i], new.fast_dd[b, i] = fast_d2, fast_d1, fast_dd
            new.calm_n[b, i], new.n_run[b, i], new.s1[b, i], new.s2[b, i] = calm_n, count, s1, s2
            new.impulse[b, i], new.const_n[b, i], new.pred[b, i], new.code[b, i] = impulse, const_n, c.pred[b, i], code
            new.last_raw[b, i] = r if np.isfinite(r) else c.last_raw[b, i]


@kernel
def _keep(c, new, b, i):
    """Element (b, i) of the state kept as it is."""
    new.mode[b, i], new.offset[b, i], new.nu_prev[b, i], new.dnu_prev[b, i] = \
        c.mode[b, i], c.offset[b, i], c.nu_prev[b, i], c.dnu_prev[b, i]
    new.var_nu[b, i], new.var_d2[b, i], new.fast_d2[b, i], new.fast_d1[b, i], new.fast_dd[b, i] = \
        c.var_nu[b, i], c.var_d2[b, i], c.fast_d2[b, i], c.fast_d1[b, i], c.fast_dd[b, i]
    new.calm_n[b, i], new.n_run[b, i], new.s1[b, i], new.s2[b, i], new.impulse[b, i] = \
        c.calm_n[b, i], c.n_run[b, i], c.s1[b, i], c.s2[b, i], c.impulse[b, i]
    new.last_raw[b, i], new.const_n[b, i], new.pred[b, i], new.code[b, i] = \
        c.last_raw[b, i], c.const_n[b, i], c.pred[b, i], c.code[b, i]



def _fresh(c: ChannelState) -> ChannelState:
    return ChannelState(*(np.empty_like(x) for x in c))


class SensorCheck:
    """The sensor check's set-up constants for a batch (module doc), and its period."""

    def __init__(self, T, a_max, bandwidth, q_step, q_white, v_measured, v_white, params):
        self.T = T
        p = params
        # |d²ν| of the position innovation under any change of torque: a_max T² (the
        # acceleration's own change within a period; the observer's correction terms are
        # smooth: measured, free swing, lock, stuck, bias, partial losses and the
        # paper's disturbance give max |d²ν| <= 1.9e-4 rad = 4 σ of a 17-bit encoder's
        # noise, against a_max T² = 1.1e-3 on the paper arm's joint2); of a measured
        # velocity's innovation: a_max T
        self.d2_q = a_max * T * T
        self.d2_v = a_max * T
        self.v_valid = p.sensor_speed
        q_noise2 = q_white ** 2 + q_step ** 2 / 12.0
        self.floor_q = np.maximum(q_noise2, 1e-18)
        self.floor_v = np.maximum(v_white ** 2, 1e-18)
        self.v_measured = np.broadcast_to(np.asarray(v_measured, dtype=bool)[:, None], q_step.shape)
        # a constant raw reading is plausible for a standing joint when the count dominates the noise
        self.q_still = q_white < 0.25 * q_step
        self.w_slow = T / p.sensor_tau
        self.w_fast = T / p.suspect_time
        self.suspect_n = max(2, int(round(p.suspect_time / T)))
        self.frozen_n = max(2, int(round(p.frozen_time / T)))
        # the periods of bitwise-constant readings that a live encoder's white noise σ
        # makes improbable (< 1e-9) even for a joint standing still at the middle of a
        # count Δ, where a reading stays with probability erf(Δ / (2√2 σ)) per period:
        # 22 at σ = Δ, 55 at Δ/2, 446 at Δ/4, none without noise; never fewer than frozen_n
        with np.errstate(divide="ignore", invalid="ignore"):
            stay = np.where(q_white > 0, _erf(q_step / (2.0 * np.sqrt(2.0) * np.where(q_white > 0, q_white, 1.0))),
                            1.0)
            n_stat = np.where(stay < 1.0 - 1e-12, np.log(1e-9) / np.log(np.maximum(stay, 1e-300)), np.inf)
        self.frozen_stat_n = np.maximum(np.ceil(n_stat), self.frozen_n)
        shape = self.floor_q.shape
        # a measured velocity is not quantised: with any white noise a bitwise-constant
        # reading for frozen_n periods is a frozen sensor (the observer follows the frozen
        # reading, so the innovation stays small and the other rule never fires: measured,
        # a tachometer frozen at 0.3 s on the paper arm went unclassified, read as
        # actuator alarms and a noise burst, and the arm ended 4.8 rad off); without
        # noise a standing joint reads a constant too, so never then
        self.frozen_stat_v = np.where(np.broadcast_to(v_white, shape) > 0, float(self.frozen_n), np.inf)
        self.v_measured = np.ascontiguousarray(self.v_measured)
        self.every = np.ones(shape, dtype=bool)

    def _reading(self, name, x) -> np.ndarray:
        try:
            a = np.ascontiguousarray(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ParameterError(f"SensorCheck.step: {name} must be an array of real numbers ({exc})") from None
        if a.shape != self.floor_q.shape:
            raise DimensionError(f"SensorCheck.step: {name} has shape {a.shape}; it must be (B, n) = "
                                 f"{self.floor_q.shape}")
        return a

    def initial(self, B, n):
        return _channel_start(B, n, self.floor_q), _channel_start(B, n, self.floor_v)

    def step(self, cq: ChannelState, cv: ChannelState, k, q_m, v_m):
        """(new channel states, q to use, q̇ to use, sensor code (B, n)) of period k (an
        integer) from the readings q_m, v_m (B, n); raises a named error on anything else
        (the kernel indexes the arrays without bounds checks)."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise ParameterError(f"SensorCheck.step: the period k must be an integer, got {k!r}")
        q_m, v_m = self._reading("q_m", q_m), self._reading("v_m", v_m)
        shape = self.floor_q.shape
        for name, c in (("cq", cq), ("cv", cv)):
            if not isinstance(c, ChannelState):
                raise ParameterError(f"SensorCheck.step: {name} must be a ChannelState, got {type(c).__name__}")
            if not all(getattr(x, "shape", None) == shape for x in c):      # the cheap test every period
                bad = next(f for f, x in zip(c._fields, c, strict=True) if np.shape(x) != shape)
                raise DimensionError(f"SensorCheck.step: {name}.{bad} has shape {np.shape(getattr(c, bad))}; "
                                     f"every field must be (B, n) = {shape}")
        moving = self.v_measured & np.isfinite(cv.pred) & (np.abs(v_m) > 6.0 * np.sqrt(cv.var_nu))
        # beyond sensor_speed the one-period prediction's own error (centripetal terms that
        # change within the period) exceeds the bound: the jump test is not valid there
        # (the controller's predicted speed: a measured one is what a sensor fault spoils)
        fast = (np.isfinite(cv.pred) & (np.abs(cv.pred) > self.v_valid)).any(axis=1)
        new_q, q_use, q_replaced = _fresh(cq), np.empty_like(q_m), np.empty(q_m.shape, dtype=bool)
        _channel_rows(cq, new_q, q_m, int(k), self.d2_q, fast, self.floor_q, ~self.q_still | moving, self.every,
                      self.w_slow, self.w_fast, self.suspect_n, self.frozen_n, ENC_BIAS, ENC_FROZEN, ENC_NOISE,
                      self.frozen_stat_n, True, q_use, q_replaced)
        v_pred = np.where(np.isfinite(cv.pred), cv.pred, v_m)
        if self.v_measured.any():
            new_v, v_use, v_replaced = _fresh(cv), np.empty_like(v_m), np.empty(v_m.shape, dtype=bool)
            _channel_rows(cv, new_v, v_m, int(k), self.d2_v, fast, self.floor_v, self.every, self.v_measured,
                          self.w_slow, self.w_fast, self.suspect_n, self.frozen_n, VEL_FAULT, VEL_FAULT, VEL_FAULT,
                          self.frozen_stat_v, False, v_use, v_replaced)
            cv = new_v
        else:
            v_use = v_m
        # a drive's differentiated velocity is made from the faulty reading
        v_use = np.where(~self.v_measured & q_replaced, v_pred, v_use)
        code = np.where(new_q.code > 0, new_q.code, cv.code)
        return new_q, cv, q_use, v_use, code
