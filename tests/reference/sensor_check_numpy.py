"""Plain-numpy reference of the diagnosis's sensor check (one period of one channel).

This is the numpy implementation the package used before the sensor check's per-period
rule became a numba kernel (``git show b043199:dsmc_pin/diagnosis.py``, ``_channel_step``
and ``SensorCheck.step``), kept as an independent reference: whole-array numpy
expressions over (B, n), sharing no per-period code with the kernel
(``dsmc_pin/sensor_check.py``).  ``ref_check_step(check, ...)`` takes the package's
``SensorCheck`` for its set-up constants only (the bounds, floors and window lengths).
Two changes from that version, made in both.  A measured velocity with white noise is
frozen after ``frozen_n`` bitwise-constant readings (``SensorCheck.frozen_stat_v``; the
old velocity channel had no constancy rule).  And the reading's weight, a fourth root, is two
square roots instead of ``** 0.25`` (numpy's power is the CPU's SIMD routine, which
differs in the last bit from the libm power a kernel calls for about 5 % of arguments;
two correctly rounded square roots are the same everywhere).
"""

from __future__ import annotations

import numpy as np

from dsmc_pin.sensor_check import ENC_BIAS, ENC_FROZEN, ENC_NOISE, SENSOR_SUSPECT, VEL_FAULT, ChannelState
from reference import check_rows

_NORMAL, _SUSPECT, _FROZEN, _NOISY = range(4)      # a channel's modes (the package's numbering)

__all__ = ["ref_channel_step", "ref_check_step"]


def ref_channel_step(c, raw, k, *, d2_phys, floor2, implausible, w_slow, w_fast, suspect_n, frozen_n,
                  codes, frozen_stat_n=np.inf, whiteness=False):
    """One period of the sensor check on one channel (:class:`SensorCheck`).

    raw : the reading (B, n); c.pred : the controller's prediction of it.  Returns (state,
    the reading to use, where the reading was replaced by the prediction).  ``codes`` =
    (bias, frozen, noise) codes of this channel.
    """
    # what the whole-array expressions rely on (they would broadcast anything else):
    # (B, n) float readings and state, integer modes and codes, boolean masks, an integer k
    B, n = np.shape(raw)
    floats = [x for f, x in zip(c._fields, c, strict=True) if f not in ("mode", "code", "impulse")]
    check_rows(B, n, raw, *floats, floor2, np.broadcast_to(d2_phys, (B, n)))
    for x, kind in ((c.mode, "i"), (c.code, "i"), (c.impulse, "b"), (implausible, "b")):
        assert isinstance(x, np.ndarray) and x.shape == (B, n) and x.dtype.kind == kind, (x.shape, x.dtype, kind)
    assert isinstance(k, (int, np.integer)) and not isinstance(k, bool), k
    assert np.all(np.asarray(frozen_stat_n) >= frozen_n), "the statistical run is never shorter than frozen_n"
    bias_code, frozen_code, noise_code = codes
    have = np.isfinite(c.pred) & np.isfinite(raw) & (k > 1)
    pred = np.where(have, c.pred, raw)
    nu = np.where(have, raw - c.offset - pred, 0.0)
    dnu = nu - c.nu_prev
    d2 = dnu - c.dnu_prev
    sd_nu, sd_d2 = np.sqrt(c.var_nu), np.sqrt(c.var_d2)
    bound = d2_phys + 6.0 * sd_d2                    # what any torque (and the noise) can do to d²ν
    over = have & (np.abs(d2) > bound)
    # a jump on another joint of the scenario in the same period: a lock's impulse moves the
    # coupled joints too, a sensor's fault only its own reading
    elsewhere = (over.sum(axis=1, keepdims=True) - over) > 0
    const = raw == c.last_raw
    const_n = np.where(const, c.const_n + 1.0, 0.0)
    mode, offset, count, s1, s2, code, impulse = c.mode, c.offset, c.n_run, c.s1, c.s2, c.code, c.impulse
    normal = (mode == _NORMAL) & have
    jumped = normal & over
    far = np.abs(nu) > bound + 6.0 * sd_nu            # the prediction has moved away from the reading
    # frozen: constant for frozen_n periods while implausible with the prediction away,
    # or constant for frozen_stat_n periods, which a live sensor's noise makes improbable
    stuck_raw = normal & ~jumped & (((const_n >= frozen_n) & implausible & far) | (const_n >= frozen_stat_n))
    fast_d2 = np.where(normal | (mode == _NOISY), (1.0 - w_fast) * c.fast_d2 + w_fast * d2 * d2, c.fast_d2)
    fast_d1 = np.where(normal | (mode == _NOISY), (1.0 - w_fast) * c.fast_d1 + w_fast * dnu * dnu, c.fast_d1)
    fast_dd = np.where(normal | (mode == _NOISY), (1.0 - w_fast) * c.fast_dd + w_fast * dnu * c.dnu_prev, c.fast_dd)
    # a burst of noise: the innovation's second differences far above their normal level,
    # either beyond what any torque can do to them (d2_phys), or *white*: consecutive
    # increments anti-correlated (ρ₁ = −1/2 for white noise) where the innovation of a
    # torque, integrated twice, is smooth (ρ₁ → 1); at a 5 ms period d2_phys = a_max T²
    # hid bursts of 3e-3 rad (measured: 1 of 11 noise bursts of the benchmark classified)
    # (not beyond sensor_speed, where d2_phys is infinite: the one-period prediction's own
    # error is not smooth there; measured, a passive Panda link's spin read as white)
    # (the encoder's channel only: a measured velocity's innovation is white already,
    # and the test read a fault-free Z1 wrist's velocity as noisy)
    # (and not within 10 suspect windows of a jump on any joint of the scenario: a lock's
    # impulse and the observer's answer to it read as white on the locked joint)
    calm_n = np.where(over.any(axis=1, keepdims=True), 0.0, c.calm_n + 1.0)
    white = whiteness & (fast_dd < -0.25 * fast_d1) & np.isfinite(d2_phys) & (calm_n > 10.0 * suspect_n)
    hot = (fast_d2 > 9.0 * c.var_d2) & ((fast_d2 > d2_phys * d2_phys) | white)
    run = np.where(normal & hot & ~jumped, count + 1.0, np.where(normal, 0.0, count))
    burst = normal & ~jumped & (run >= suspect_n)
    count = np.where(jumped | stuck_raw | burst, 0.0, run)
    mode = np.where(stuck_raw, _FROZEN, np.where(jumped, _SUSPECT, np.where(burst, _NOISY, mode)))
    # a suspect reading is already a sensor fault (of a type decided at the window's end)
    code = np.where(stuck_raw, frozen_code, np.where(burst, noise_code, np.where(jumped & (code == 0),
                                                                                 SENSOR_SUSPECT, code)))
    s1, s2 = np.where(jumped, 0.0, s1), np.where(jumped, 0.0, s2)
    impulse = np.where(jumped, elsewhere, impulse)
    # suspect: the reading is not used; its innovation is collected over the window
    sus = mode == _SUSPECT
    s1, s2 = np.where(sus, s1 + nu, s1), np.where(sus, s2 + nu * nu, s2)
    count = np.where(sus, count + 1.0, count)
    resync = np.zeros_like(sus)
    end = sus & (count >= suspect_n)
    if end.any():
        m = s1 / np.maximum(count, 1.0)
        sd = np.sqrt(np.maximum(s2 / np.maximum(count, 1.0) - m * m, 0.0))
        frozen = end & (const_n >= count) & (implausible | ~impulse)
        biased = end & ~frozen & (sd <= np.maximum(3.0 * sd_nu, bound)) & (np.abs(m) > np.maximum(bound, 6.0 * sd_nu))
        noisy = end & ~frozen & ~biased & (sd > 3.0 * sd_nu) & ~impulse
        offset = np.where(biased, offset + m, offset)
        nu = np.where(biased, nu - m, nu)
        mode = np.where(frozen, _FROZEN, np.where(noisy, _NOISY, np.where(end, _NORMAL, mode)))
        # the window's class; a glitch, or an offset back to ~0 (the bias ended), clears it
        code = np.where(frozen, frozen_code, np.where(noisy, noise_code, np.where(end, 0, code)))
        code = np.where(biased & (np.abs(offset) > bound), bias_code, code)
        count = np.where(end, 0.0, count)
        fast_d2 = np.where(end, c.var_d2, fast_d2)
        resync = end & ~frozen
    # frozen: until the reading moves again, which is then trusted again (offset 0)
    moved = (mode == _FROZEN) & ~const & have
    mode = np.where(moved, _NORMAL, mode)
    code = np.where(moved, 0, code)
    offset = np.where(moved, 0.0, offset)
    nu = np.where(moved, raw - pred, nu)
    resync = resync | moved
    # noisy: the reading weighs var_d2 / fast_d2 (the Kalman gain for the larger noise);
    # normal again after suspect_n calm periods
    noi = mode == _NOISY
    calm = noi & (fast_d2 < 4.0 * c.var_d2)
    count = np.where(noi, np.where(calm, count + 1.0, 0.0), count)
    back = noi & (count >= suspect_n)
    mode = np.where(back, _NORMAL, mode)
    code = np.where(back, 0, code)
    count = np.where(back, 0.0, count)
    # the reading's weight: the observer's gains scale about as the noise's std^-1/2, so
    # (var_d2 / fast_d2)^(1/4), never below 0.1 (a 10× lower bandwidth, not dead reckoning)
    w = np.clip(np.sqrt(np.sqrt(c.var_d2 / np.maximum(fast_d2, 1e-300))), 0.1, 1.0)
    replaced = have & ((mode == _SUSPECT) | (mode == _FROZEN))
    used = np.where(replaced, pred, np.where(have & (mode == _NOISY), pred + w * nu, raw - offset))
    # normal statistics learn while normal and inside the bound (a plain mean at first)
    learn = (mode == _NORMAL) & have & ~over & ~resync
    ws = np.maximum(w_slow, 1.0 / (k + 1.0))
    var_nu = np.maximum(np.where(learn, (1.0 - ws) * c.var_nu + ws * nu * nu, c.var_nu), floor2)
    var_d2 = np.maximum(np.where(learn, (1.0 - ws) * c.var_d2 + ws * d2 * d2, c.var_d2), 6.0 * floor2)
    keep = replaced | resync
    new = ChannelState(mode, offset, np.where(replaced, 0.0, nu), np.where(keep, 0.0, dnu), var_nu, var_d2, fast_d2,
                       fast_d1, fast_dd, calm_n, count, s1, s2, impulse, np.where(np.isfinite(raw), raw, c.last_raw),
                       const_n, c.pred, code)
    return new, used, replaced


def ref_check_step(self, cq, cv, k, q_m, v_m):
    """``SensorCheck.step`` of the numpy version: (new channel states, q to use, q̇ to use, sensor code)."""
    B, n = self.floor_q.shape
    check_rows(B, n, q_m, v_m)
    assert self.v_measured.shape == (B, n) and self.v_measured.dtype == bool, self.v_measured.shape
    moving = self.v_measured & np.isfinite(cv.pred) & (np.abs(v_m) > 6.0 * np.sqrt(cv.var_nu))
    # beyond sensor_speed the one-period prediction's own error (centripetal terms that
    # change within the period) exceeds the bound: the jump test is not valid there
    # (the controller's predicted speed: a measured one is what a sensor fault spoils)
    fast = (np.isfinite(cv.pred) & (np.abs(cv.pred) > self.v_valid)).any(axis=1, keepdims=True)
    cq, q_use, q_replaced = ref_channel_step(cq, q_m, k, d2_phys=np.where(fast, np.inf, self.d2_q),
                                          floor2=self.floor_q, implausible=~self.q_still | moving,
                                          w_slow=self.w_slow,
                                          w_fast=self.w_fast, suspect_n=self.suspect_n, frozen_n=self.frozen_n,
                                          codes=(ENC_BIAS, ENC_FROZEN, ENC_NOISE),
                                          frozen_stat_n=self.frozen_stat_n, whiteness=True)
    v_pred = np.where(np.isfinite(cv.pred), cv.pred, v_m)
    if self.v_measured.any():
        cv2, v_use, _ = ref_channel_step(cv, v_m, k, d2_phys=np.where(fast, np.inf, self.d2_v),
                                      floor2=self.floor_v,
                                      implausible=np.ones_like(self.q_still), w_slow=self.w_slow,
                                      w_fast=self.w_fast, suspect_n=self.suspect_n, frozen_n=self.frozen_n,
                                      codes=(VEL_FAULT, VEL_FAULT, VEL_FAULT), frozen_stat_n=self.frozen_stat_v)
        cv = ChannelState(*(np.where(self.v_measured, a, b) for a, b in zip(cv2, cv, strict=True)))
        v_use = np.where(self.v_measured, v_use, v_m)
    else:
        v_use = v_m
    # a drive's differentiated velocity is made from the faulty reading
    v_use = np.where(~self.v_measured & q_replaced, v_pred, v_use)
    code = np.where(cq.code > 0, cq.code, cv.code)
    return cq, cv, q_use, v_use, code
