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
latency (one for the batch: the diagnosis pairs it)."""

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
from dsmc_pin.faults import EncoderBias, EncoderNoise, FrozenEncoder, LockedJoint, VelocitySensorFault
from dsmc_pin.references import paper_reference
from dsmc_pin.sensor_check import SENSOR_CODES, SensorCheck
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import SimOptions, simulate_batch

pytestmark = pytest.mark.slow


def _equal(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (what, a.dtype, b.dtype, a.shape, b.shape)
    same = (a == b) | (np.isnan(a) & np.isnan(b)) if a.dtype.kind == "f" else a == b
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
