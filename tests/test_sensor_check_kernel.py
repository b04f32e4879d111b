"""The sensor check's kernel (``dsmc_pin/sensor_check.py``) against its numpy reference
(``tests/reference/sensor_check_numpy.py``, the package's implementation before the
kernel), bit for bit, period by period, inside real diagnosed batches: every call of
``SensorCheck.step`` is also evaluated by the reference on the same inputs, and the
channel states, the readings to use and the codes must be equal (NaN where NaN).

The batches are built so that every branch of the rule runs (checked at the end, not
assumed): a bias step that ends, a frozen encoder (with and without a velocity sensor),
a noise burst, a biased and a frozen tachometer, a lock (an impulse seen on the coupled
joint), a healthy arm, rows with and without a measured velocity in one batch (the
velocity channel checked on some rows only), coarse and fine encoders, a period of
latency (one for the batch: the diagnosis pairs it).

A second test drives the two directly on random and adversarial channel states (NaN,
±inf, signed zeros, denormals, every mode and code, counters at their thresholds,
readings held constant, a smooth innovation far from the prediction, 1 to 7 joints),
chained over periods; it reaches the branches the closed loop does not (the frozen and
noise rules without a jump, a frozen reading that moves again, non-finite readings).
A review's mutants of the kernel (a threshold's >= for >, a non-finite reading taken as
finite, an offset kept when a frozen reading moves, ...) each fail it (checked: eight
of eight, where the closed-loop test caught two).  The constants of
:class:`SensorCheck` are shared with the reference, so neither test checks them."""

from __future__ import annotations

import numpy as np
import pytest
from reference.sensor_check_numpy import ref_check_step

from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.cases import Case
from dsmc_pin.controllers import make_controller
from dsmc_pin.diagnosis import DiagnosisParams
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.errors import DimensionError, ParameterError
from dsmc_pin.faults import EncoderBias, EncoderNoise, FrozenEncoder, LockedJoint, VelocitySensorFault
from dsmc_pin.references import paper_reference
from dsmc_pin.sensor_check import SENSOR_CODES, ChannelState, SensorCheck
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import SimOptions, simulate_batch

pytestmark = pytest.mark.slow


def _equal(a, b, what):
    """Equal bit for bit (signed zeros told apart), any NaN equal to any NaN."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (what, a.dtype, b.dtype, a.shape, b.shape)
    if a.dtype.kind == "f":
        same = (a.view(np.uint64) == b.view(np.uint64)) | (np.isnan(a) & np.isnan(b))
    else:
        same = a == b
    assert same.all(), (what, np.argwhere(~same)[:3], a[~same][:3], b[~same][:3])


@pytest.fixture
def compared(monkeypatch):
    """SensorCheck.step, each call checked against the reference; returns what was seen."""
    seen = {"calls": 0, "modes": set(), "codes": set(), "partial_v": False}
    kernel_step = SensorCheck.step

    def both(self, cq, cv, k, q_m, v_m):
        ref = ref_check_step(self, cq, cv, k, np.asarray(q_m, float), np.asarray(v_m, float))
        got = kernel_step(self, cq, cv, k, q_m, v_m)
        for (name, x), y in zip(zip(("q state", "v state"), got[:2], strict=True), ref[:2], strict=True):
            for field, a, b in zip(x._fields, x, y, strict=True):
                _equal(a, b, f"{name}.{field}, period {k}")
        for name, a, b in zip(("q_use", "v_use", "code"), got[2:], ref[2:], strict=True):
            _equal(a, b, f"{name}, period {k}")
        seen["calls"] += 1
        seen["modes"] |= set(np.unique(got[0].mode)) | set(np.unique(got[1].mode[self.v_measured]))
        seen["codes"] |= set(np.unique(got[4]))
        seen["partial_v"] |= bool(self.v_measured.any() and not self.v_measured.all())
        return got

    monkeypatch.setattr(SensorCheck, "step", both)
    return seen


PARAMS = DiagnosisParams()


def _case(ctrl, faults, b, velocity="measured", bits=17):
    s = Sensors(counts_per_rev=2 ** bits, q_std=1e-5, v_std=1e-3, latency=1, velocity=velocity, seed=b)
    return Case(ctrl, paper_reference(), np.array([0.5, 0.05 * b]), faults=faults, disturbance=paper_disturbance(),
                sensors=s, actuators=Actuators(limit="urdf"), diagnosis=PARAMS)


def test_the_kernel_equals_the_numpy_reference_in_diagnosed_batches(compared):
    arm = Arm.paper()
    ctrl = make_controller("dsmc", arm)
    cases = [
        _case(ctrl, [EncoderBias("joint2", 0.3, end=0.6, offset=0.05)], 0),
        _case(ctrl, [FrozenEncoder("joint1", 0.3, end=0.55)], 1),
        _case(ctrl, [FrozenEncoder("joint1", 0.3)], 2, velocity="differentiated"),
        _case(ctrl, [EncoderNoise("joint2", 0.2, end=0.6, std=2e-3)], 3, bits=14),
        _case(ctrl, [VelocitySensorFault("joint1", 0.3, end=0.5, offset=0.5)], 4),
        _case(ctrl, [VelocitySensorFault("joint2", 0.3, frozen=True)], 5),
        _case(ctrl, [LockedJoint(0, 0.4)], 6),
        _case(ctrl, [], 7, velocity="differentiated", bits=12),
    ]
    out = simulate_batch(arm, cases, SimOptions(duration=0.9, dt=1e-3, record_every=0), threads=1)
    assert not any(o.diverged for o in out)
    assert compared["calls"] >= 850
    # every branch ran: the four modes, every sensor code, and a batch checking the
    # velocity channel on some rows only
    assert compared["modes"] == {0, 1, 2, 3}, compared["modes"]
    assert set(SENSOR_CODES) <= compared["codes"], compared["codes"]
    assert compared["partial_v"]


# ---------------------------------------------------------------------------- direct, random states
SPECIAL = np.array([-1.0, np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-300, -1e-300, 1e300, 5e-324])


def _sprinkle(rng, x, p):
    x = x.copy()
    m = rng.random(x.shape) < p
    x[m] = rng.choice(SPECIAL, m.sum())
    return x


def _state(rng, chk, B, n, floor, bound, p):
    sn, fn = chk.suspect_n, chk.frozen_n
    unit = rng.choice([1e-6, 1e-4, bound, 10 * bound], size=(B, n))

    def f():
        return _sprinkle(rng, unit * rng.standard_normal((B, n)), p)
    var_d2 = _sprinkle(rng, np.abs(unit * rng.standard_normal((B, n))) ** 2 + 6 * floor, p)
    fast_d1 = np.abs(f())
    return ChannelState(
        rng.integers(0, 4, (B, n)).astype(np.int64), f(), f(), f(),
        _sprinkle(rng, np.abs(unit * rng.standard_normal((B, n))) ** 2 + floor, p), var_d2,
        _sprinkle(rng, var_d2 * rng.choice(np.array([0.5, 3.0, 8.9, 9.1, 100.0]), (B, n)), p),
        fast_d1, fast_d1 * rng.choice(np.array([-0.5, -0.26, -0.24, 0.3, 1.0]), (B, n)),
        rng.choice(np.array([0.0, 10 * sn - 1, 10 * sn, 10 * sn + 1, 1e6]), (B, n)),
        _sprinkle(rng, rng.choice(np.array([0.0, sn - 2, sn - 1, sn, sn + 3, 10 * sn + 1]), (B, n)), p / 4),
        f(), np.abs(f()), rng.random((B, n)) < 0.5, f(),
        rng.choice(np.array([0.0, fn - 2, fn - 1, fn, sn - 1, sn, 54.0, 55.0, 1e9]), (B, n)),
        f() + rng.choice(np.array([0.0, 1.0, -2.0, 20.0]), (B, n)),       # some beyond sensor_speed
        rng.choice(np.array([0, 7, 8, 9, 10, 11]), (B, n)).astype(np.int64))


def _reading(rng, c, p):
    B, n = c.pred.shape
    unit = rng.choice([0.0, 1e-6, 1e-4, 1e-3, 1e-1], size=(B, n))
    raw = np.where(np.isfinite(c.pred), c.pred, 0.0) + c.offset * (rng.random((B, n)) < 0.5) \
        + unit * rng.standard_normal((B, n))
    return _sprinkle(rng, np.where(rng.random((B, n)) < 0.3, c.last_raw, raw), p)


def _smooth_far(rng, c, x):
    """On some elements: the reading held, its innovation smooth and far from the prediction."""
    m = rng.random(x.shape) < 0.5
    nu = x - c.offset - c.pred
    return c._replace(last_raw=np.where(m, x, c.last_raw), nu_prev=np.where(m, nu - 1e-12, c.nu_prev),
                      dnu_prev=np.where(m, 1e-12, c.dnu_prev),
                      mode=np.where(m & (rng.random(x.shape) < 0.7), 0, c.mode))


def test_the_kernel_equals_the_numpy_reference_on_random_states():
    rng = np.random.default_rng(0)
    seen = {"modes": set(), "codes": set(), "calls": 0}
    with np.errstate(all="ignore"):
        for trial in range(300):
            B, n = int(rng.choice([1, 2, 5])), int(rng.choice([1, 3, 7]))
            vm = (rng.random(B) < 0.5) & (trial % 4 != 0)
            chk = SensorCheck(float(rng.choice([1e-3, 5e-3])), 1e3 * rng.choice([0.1, 1.0, 10.0], (B, n)), 150.0,
                              rng.choice([0.0, 2 * np.pi / 2 ** 12, 2 * np.pi / 2 ** 17], (B, n)),
                              rng.choice([0.0, 1e-5, 1e-3], (B, n)), vm, rng.choice([0.0, 1e-3], (B, n)),
                              DiagnosisParams())
            p = float(rng.choice([0.0, 0.02, 0.2, 0.6]))
            cq = _state(rng, chk, B, n, chk.floor_q, chk.d2_q.mean(), p)
            cv = _state(rng, chk, B, n, chk.floor_v, chk.d2_v.mean(), p)
            k = int(rng.choice([0, 1, 2, 3, 100, 10 ** 6]))
            for _ in range(int(rng.choice([1, 5, 30]))):
                q, v = _reading(rng, cq, p), _reading(rng, cv, p)
                if rng.random() < 0.3:
                    cq, cv = _smooth_far(rng, cq, q), _smooth_far(rng, cv, v)
                ref = ref_check_step(chk, cq, cv, k, q.copy(), v.copy())
                got = chk.step(cq, cv, k, q.copy(), v.copy())
                for name, x, y in (("q state", got[0], ref[0]), ("v state", got[1], ref[1])):
                    for field, a, b in zip(x._fields, x, y, strict=True):
                        _equal(a, b, f"trial {trial}: {name}.{field}")
                for name, a, b in zip(("q_use", "v_use", "code"), got[2:], ref[2:], strict=True):
                    _equal(a, b, f"trial {trial}: {name}")
                seen["modes"] |= set(np.unique(got[0].mode))
                seen["codes"] |= set(np.unique(got[4]))
                seen["calls"] += 1
                cq = got[0]._replace(pred=_sprinkle(rng, q + 1e-4 * rng.standard_normal(q.shape), p / 4))
                cv = got[1]._replace(pred=_sprinkle(rng, v + 1e-3 * rng.standard_normal(v.shape), p / 4))
                k += 1
    assert seen["modes"] == {0, 1, 2, 3} and set(SENSOR_CODES) <= seen["codes"], seen
    assert seen["calls"] > 2000


def test_bad_input_to_the_sensor_check_is_a_named_error():
    """The kernel indexes without bounds checks: a wrong shape must be refused before it
    (a review found a (B + 3, n) reading crashing the process, a (B, 1) one filling the
    state with uninitialised memory)."""
    chk = SensorCheck(1e-3, np.full((2, 3), 1e3), 150.0, np.zeros((2, 3)), np.full((2, 3), 1e-5),
                      np.array([True, False]), np.full((2, 3), 1e-3), DiagnosisParams())
    cq, cv = chk.initial(2, 3)
    good = np.zeros((2, 3))
    for bad in (np.zeros((5, 3)), np.zeros((2, 1)), np.zeros((1, 3)), np.zeros(3), 0.0):
        with pytest.raises(DimensionError, match=r"\(B, n\) = \(2, 3\)"):
            chk.step(cq, cv, 5, bad, good)
        with pytest.raises(DimensionError, match=r"\(B, n\) = \(2, 3\)"):
            chk.step(cq, cv, 5, good, bad)
    with pytest.raises(DimensionError, match="cv.var_nu"):
        chk.step(cq, cv._replace(var_nu=np.zeros((2, 1))), 5, good, good)
    with pytest.raises(ParameterError, match="integer"):
        chk.step(cq, cv, 1.5, good, good)
    with pytest.raises(ParameterError, match="real numbers"):
        chk.step(cq, cv, 5, [["a", "b", "c"]] * 2, good)
    out = chk.step(cq, cv, 5, good.tolist(), good.astype(np.float32))      # lists and float32 are fine
    assert out[2].shape == (2, 3) and out[2].dtype == np.float64
