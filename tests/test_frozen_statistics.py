"""The sensor check's statistical frozen-encoder rule (issue 19 §1): a reading bitwise
constant for longer than a live encoder's white noise makes plausible (P < 1e-9, even for
a joint standing at the middle of a count) is frozen, whether or not the controller's
prediction has moved away from it; a live noisy reading of a standing joint never is."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dsmc_pin.diagnosis import ENC_FROZEN, DiagnosisParams, SensorCheck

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
