"""The sensor check's statistical rules (issue 19 §1).  A reading bitwise constant for
longer than a live encoder's white noise makes plausible (P < 1e-9, even for a joint
standing at the middle of a count) is frozen, whether or not the controller's prediction
has moved away from it; a live noisy reading of a standing joint never is.  A burst of
encoder noise below what a torque could do to the innovation is told by its whiteness;
a torque-like (smooth) innovation of the same size is not noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dsmc_pin.diagnosis import DiagnosisParams
from dsmc_pin.sensor_check import ENC_FROZEN, ENC_NOISE, VEL_FAULT, SensorCheck

T, STEP = 1e-3, 1e-3          # control period (s), encoder count Δ (rad)


def _check(sigma):
    return SensorCheck(T, np.full((1, 1), 1e3), 150.0, np.full((1, 1), STEP), np.full((1, 1), sigma),
                       np.array([False]), np.zeros((1, 1)), DiagnosisParams())


@pytest.mark.parametrize("ratio", [1.0, 0.5, 0.25])
def test_the_run_length_bound_is_the_noise_models(ratio):
    """n = log(1e-9) / log(erf(Δ / (2√2 σ))), floored at frozen_time's periods."""
    c = _check(ratio * STEP)
    n = math.log(1e-9) / math.log(math.erf(1.0 / (2.0 * math.sqrt(2.0) * ratio)))
    assert c.frozen_stat_n[0, 0] == max(math.ceil(n), c.frozen_n)


def _feed(c, readings):
    """Run the check over a reading sequence with an exact prediction (the innovation
    never moves away); the codes per period."""
    cq, cv = c.initial(1, 1)
    codes = []
    for k, x in enumerate(readings):
        q = np.full((1, 1), x)
        cq = cq._replace(pred=q.copy())
        cv = cv._replace(pred=np.zeros((1, 1)))
        cq, cv, _, _, code = c.step(cq, cv, k, q, np.zeros((1, 1)))
        codes.append(int(code[0, 0]))
    return np.array(codes)


def test_a_live_noisy_reading_of_a_standing_joint_is_never_frozen():
    """A joint standing at the middle of a count (the worst case), σ = Δ/2: 50 000
    periods of live readings, no frozen code (the longest constant run is far below 55)."""
    rng = np.random.default_rng(0)
    x = STEP * np.rint((3.0 * STEP + 0.5 * STEP * rng.standard_normal(50_000)) / STEP)
    assert not (_feed(_check(0.5 * STEP), x) == ENC_FROZEN).any()


def test_a_held_reading_is_frozen_once_the_noise_makes_it_improbable():
    """The same live reading, then held: frozen exactly when the constant run reaches the
    bound, though the prediction equals the reading (the rule with the prediction moved
    away cannot see it)."""
    c = _check(0.5 * STEP)
    rng = np.random.default_rng(1)
    live = STEP * np.rint((3.0 * STEP + 0.5 * STEP * rng.standard_normal(2000)) / STEP)
    held = np.full(200, live[-1])
    codes = _feed(c, np.concatenate([live, held]))
    first = int(np.flatnonzero(codes == ENC_FROZEN)[0])
    # the constant run starts at the last live reading that differs from the held value
    run_start = int(np.flatnonzero(live != live[-1])[-1]) + 1
    assert first - run_start == int(c.frozen_stat_n[0, 0])


def test_a_noise_free_encoder_never_calls_a_constant_reading_frozen():
    """Without noise a standing joint reads a constant: no bound (a lock reads the same)."""
    c = _check(0.0)
    assert np.isinf(c.frozen_stat_n[0, 0])
    assert not (_feed(c, np.full(5000, 3.0 * STEP)) == ENC_FROZEN).any()


def _feed_innovation(c, nu):
    """The check over a standing joint whose reading differs from the prediction by ν."""
    cq, cv = c.initial(1, 1)
    codes = []
    for k, x in enumerate(nu):
        cq = cq._replace(pred=np.zeros((1, 1)))
        cv = cv._replace(pred=np.zeros((1, 1)))
        cq, cv, _, _, code = c.step(cq, cv, k, np.full((1, 1), x), np.zeros((1, 1)))
        codes.append(int(code[0, 0]))
    return np.array(codes)


def _slow(sigma):
    """5 ms period, a_max = 1000 rad/s²: what a torque can do to d²ν is a_max T² = 0.025 rad."""
    return SensorCheck(5e-3, np.full((1, 1), 1e3), 150.0, np.zeros((1, 1)), np.full((1, 1), sigma),
                       np.array([False]), np.zeros((1, 1)), DiagnosisParams())


def test_a_noise_burst_below_the_torque_bound_is_told_by_its_whiteness():
    """σ = 1e-5 rad, then a burst of 1e-3 rad from period 400: its d²ν (about 2.4e-3) is far
    below a_max T², yet it is classified noise within 20 periods."""
    rng = np.random.default_rng(2)
    nu = 1e-5 * rng.standard_normal(600)
    nu[400:] += 1e-3 * rng.standard_normal(200)
    codes = _feed_innovation(_slow(1e-5), nu)
    assert not (codes[:400] > 0).any()
    first = int(np.flatnonzero(codes == ENC_NOISE)[0])
    assert 400 <= first <= 420, first


def test_a_smooth_innovation_of_the_same_size_is_not_noise():
    """A torque's effect: ν = ½ a t² with a = 0.5 a_max from period 400 (d²ν = 0.0125 rad,
    above the burst's): no sensor code, the actuator diagnosis keeps it."""
    rng = np.random.default_rng(3)
    nu = 1e-5 * rng.standard_normal(600)
    k = np.arange(200)
    nu[400:] += 0.5 * 500.0 * (k * 5e-3) ** 2
    assert not (_feed_innovation(_slow(1e-5), nu) > 0).any()


# ---------------------------------------------------------------------------- a measured velocity
def _tacho(v_white):
    return SensorCheck(T, np.full((1, 1), 1e3), 150.0, np.zeros((1, 1)), np.full((1, 1), 1e-5),
                       np.array([True]), np.full((1, 1), v_white), DiagnosisParams())


def _feed_v(c, readings):
    """A live encoder (its white noise, 1e-5 rad) and the measured velocity given, both
    predictions exact; the velocity channel's codes per period."""
    cq, cv = c.initial(1, 1)
    rng = np.random.default_rng(5)
    codes = []
    for k, x in enumerate(readings):
        q, v = np.full((1, 1), 1e-5 * rng.standard_normal()), np.full((1, 1), x)
        cq, cv = cq._replace(pred=q.copy()), cv._replace(pred=v.copy())
        cq, cv, _, _, _ = c.step(cq, cv, k, q, v)
        codes.append(int(cv.code[0, 0]))
    return np.array(codes)


def test_a_noisy_tachometer_that_holds_its_reading_is_a_velocity_fault():
    """A measured velocity is not quantised: with white noise (1e-3 rad/s) a reading
    bitwise constant for frozen_time is a frozen sensor, even though the prediction
    follows it (the observer trusts it, so the innovation never moves away); live
    readings of the same noise never are."""
    c = _tacho(1e-3)
    rng = np.random.default_rng(3)
    live = 0.5 + 1e-3 * rng.standard_normal(20000)
    assert not (_feed_v(c, live) == VEL_FAULT).any()
    held = np.concatenate([live[:500], np.full(200, live[499])])
    codes = _feed_v(c, held)
    first = int(np.flatnonzero(codes == VEL_FAULT)[0])
    assert 499 + c.frozen_n - 1 <= first <= 499 + c.frozen_n + 1, (first, c.frozen_n)


def test_a_noise_free_tachometer_of_a_standing_joint_is_not_frozen():
    """Without noise a standing (or locked) joint's measured velocity is a constant 0:
    the constancy rule is off then."""
    c = _tacho(0.0)
    assert np.isinf(c.frozen_stat_v).all()
    assert not (_feed_v(c, np.zeros(2000)) == VEL_FAULT).any()
