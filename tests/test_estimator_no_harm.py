"""Issue 19, "the estimator never sits at its bounds on a healthy joint; when excitation or
resolution is too poor to estimate k, it holds k̂ and says so in the result", in the
closed loop: the paper's arm, reference and disturbance, URDF torque limits, the DSMC
without the diagnosis.  The cases are those of the issue (before the change: k̂ swung
between 0.05 and 1.5 with a 14-bit encoder and 2 periods of latency, steady error
0.04-0.09 rad against 5.7e-3 for ctc-pid; measured again with the old estimator in
docs/corrections.md)."""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.controllers import make_controller
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.faults import BiasFault, LossOfEffectiveness
from dsmc_pin.references import ConstantReference, paper_reference
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import simulate


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


def _sensors(bits, latency, seed):
    return Sensors(counts_per_rev=2 ** bits, q_std=1e-5, latency=latency, velocity="differentiated", seed=seed)


def _run(arm, controller="dsmc", *, faults=(), bits=17, latency=1, seed=1, duration=6.0, reference=None,
         disturbance=True):
    return simulate(arm, make_controller(controller, arm), reference or paper_reference(), [0.5, 0.0],
                    faults=list(faults), disturbance=paper_disturbance() if disturbance else None, duration=duration,
                    sensors=_sensors(bits, latency, seed), actuators=Actuators(limit="urdf"))


def _err(r):
    return np.abs(r.q - r.q_ref)


@pytest.mark.slow
@pytest.mark.parametrize("bits, seed", [(14, 1), (14, 2), (12, 1)])
def test_a_coarse_encoder_keeps_the_estimate_off_its_bounds(arm, bits, seed):
    """14 and 12 bits, 2 periods of latency, no fault: k̂ within 10 % of 1 after 2 s and
    never at a bound, and the steady error within 2x ctc-pid's on the same sensors."""
    r = _run(arm, bits=bits, latency=2, seed=seed)
    late = r.t >= 2.0
    k = r.estimates["k_hat"][late]
    assert np.abs(k - 1.0).max() <= 0.1, np.abs(k - 1.0).max(axis=0)
    p = make_controller("dsmc", arm).params
    assert (k > p.k_min).all() and (k < p.k_max).all()
    pid = _run(arm, "ctc-pid", bits=bits, latency=2, seed=seed)
    assert _err(r)[late].max() <= 2.0 * _err(pid)[late].max(), (_err(r)[late].max(), _err(pid)[late].max())
    held = r.estimates["k_held"]
    assert set(np.unique(held)) <= {0.0, 1.0, 2.0}


@pytest.mark.slow
def test_a_steady_command_holds_the_gain_and_says_so(arm):
    """A constant reference and no disturbance: after the start-up the command is the
    gravity torque, too steady to tell k u from b, so the law's gain holds (k_held = 1)
    and does not move while it holds, whatever the filter's k_est; the result says so."""
    r = _run(arm, reference=ConstantReference([0.5, 0.0]), duration=8.0, disturbance=False)
    # the excitation is a running variance over excitation_time = 0.5 s: the start-up's
    # commands (tens of N·m) take a few seconds to fade from it
    late = r.t >= 6.0
    held = r.estimates["k_held"][late]
    steady = held == 1.0
    assert steady.mean() > 0.5, steady.mean(axis=0)
    k = r.estimates["k_hat"][late]
    # wherever it holds for low excitation, the gain did not move since the last estimate
    assert np.all(np.diff(k, axis=0)[steady[1:]] == 0.0)
    assert r.metrics["k_hat_held"] == ["held: low excitation"] * 2, r.metrics["k_hat_held"]


@pytest.mark.slow
def test_a_bias_is_not_taken_for_a_gain(arm):
    """+5 N·m on joint1 from 4 s: k̂ stays within its bounds with margin and the error is
    back below 2e-3 rad 2 s later (before: k̂ swung between its bounds)."""
    r = _run(arm, faults=[BiasFault(0, 4.0, bias=5.0)], duration=7.0)
    k = r.estimates["k_hat"][r.t >= 2.0]
    assert k.min() > 0.5 and k.max() < 1.3, (k.min(axis=0), k.max(axis=0))
    assert _err(r)[r.t >= 6.0].max() <= 2e-3, _err(r)[r.t >= 6.0].max(axis=0)


def _ending_loss(arm):
    r = _run(arm, faults=[LossOfEffectiveness(1, 2.0, factor=0.5, end=4.0)], duration=7.0)
    e = _err(r)
    return r, e[(r.t >= 2.0) & (r.t < 4.0)].max(), e[r.t >= 4.0].max()


@pytest.mark.slow
def test_a_loss_that_ends_returns_to_healthy(arm):
    """k = 0.5 on joint2 from 2 s to 4 s: k̂ follows it down and back to 1, and the
    transient after the end stays within 1.25x the fault's own (before: a held k̂ = 0.5
    doubled the command after the end, 0.028 against 0.013 rad, 2.1x)."""
    r, during, after = _ending_loss(arm)
    k = r.estimates["k_hat"][:, 1]
    assert abs(k[(r.t >= 3.5) & (r.t < 4.0)].mean() - 0.5) <= 0.1
    assert abs(k[r.t >= 6.0].mean() - 1.0) <= 0.05
    assert after <= 1.25 * during, (after, during)
    assert _err(r)[r.t >= 5.0].max() <= 0.01


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 19's target, missed: the transient after the end is 1.22x the "
                                       "fault's (0.0165 against 0.0135 rad): at the end the held k̂ = 0.5 doubles "
                                       "the command for the ~20 ms the residual needs to see it, an error torque "
                                       "of +u against the onset's -u/2")
def test_a_loss_that_ends_has_no_larger_transient_than_the_fault(arm):
    _, during, after = _ending_loss(arm)
    assert after <= during, (after, during)


def _serial_urdf(path, name, axes, mass, inertia, com, spacing, effort, gravity=None):
    """A serial arm of identical links (mass kg, diagonal inertia kg·m², COM ``com`` m out
    along x), joints ``spacing`` m apart about ``axes``, written to ``path`` and loaded."""
    parts = [f'<robot name="{name}">', '<link name="base"/>']
    prev = "base"
    for i, axis in enumerate(axes):
        parts.append(f'''<link name="l{i}"><inertial><origin xyz="{com} 0 0"/><mass value="{mass}"/>
<inertia ixx="{inertia}" iyy="{inertia}" izz="{inertia}" ixy="0" ixz="0" iyz="0"/></inertial></link>
<joint name="j{i}" type="revolute"><parent link="{prev}"/><child link="l{i}"/>
<origin xyz="{spacing if i else 0} 0 0"/><axis xyz="{axis}"/>
<limit effort="{effort}" velocity="10" lower="-3.14" upper="3.14"/></joint>''')
        prev = f"l{i}"
    parts.append("</robot>")
    path.write_text("\n".join(parts), encoding="utf-8")
    return Arm.from_urdf(path, gravity=gravity)


def _light_arm(path):
    """A hand-written 3-joint arm, links of 0.3 kg (axes z, y, y; 0.2 m apart)."""
    return _serial_urdf(path, "light3", ("0 0 1", "0 1 0", "0 1 0"), 0.3, 1e-3, 0.1, 0.2, 20)


@pytest.mark.slow
def test_a_light_arm_says_when_its_gain_is_held(tmp_path):
    """Issue 22 item 13: on a light arm (commands of a few tenths of N·m) a loss to
    k = 0.4 cannot always be estimated; the result then says why (``k_hat_held``) and
    the law's k̂ is not left half-way on a guess (before: k̂ = 0.76 after 3 s, settle
    time null, and nothing said)."""
    from dsmc_pin.outcomes import K_HELD
    from dsmc_pin.references import SinusoidReference

    arm = _light_arm(tmp_path / "light3.urdf")
    q0 = np.zeros(3)
    r = simulate(arm, make_controller("dsmc", arm), SinusoidReference.make(0.3 * np.ones(3), 0.5, 0.0, q0), q0,
                 faults=[LossOfEffectiveness(1, 1.0, factor=0.4)], duration=4.0,
                 sensors=_sensors(17, 1, 1), actuators=Actuators(limit="urdf"))
    m = r.metrics
    assert len(m["k_hat_held"]) == 3 and set(m["k_hat_held"]) <= set(K_HELD.values()), m["k_hat_held"]
    k_final = m["k_hat_final"][1]
    settled = m["faults"][0]["k_hat_settle_time"] is not None
    if settled:
        assert abs(k_final - 0.4) <= 0.05 * 0.4 + 1e-12
    else:
        # not settled: either the law holds and says so, or it still estimates and k̂ is
        # on its way (the filter's own estimate moves towards the true k)
        assert m["k_hat_held"][1] != "estimated" or abs(r.estimates["k_est"][-1, 1] - 0.4) < abs(1.0 - 0.4), m


def _planar_chain(path, n):
    """n links of 2 kg (inertia 0.01 kg·m², COM 0.05 m out), joints 0.1 m apart, all about z."""
    return _serial_urdf(path, f"chain{n}", ("0 0 1",) * n, 2.0, 0.01, 0.05, 0.1, 100, gravity=[0.0, 0.0, 0.0])


@pytest.mark.slow
def test_a_long_chain_at_a_long_period_does_not_diverge(tmp_path):
    """Issue 22 item 14: a 60-joint planar chain at dt = 2 ms, sinusoids of 0.1 rad at
    2 Hz, ideal sensors.  dsmc diverged at 0.43 s (ctc-pid and dsmc-noadapt did not): the
    residual's O(T²) error moved k̂ by ~1e-4 and |τ| ~ 2e4 N·m made that a torque error
    that M⁻¹ (cond 8.7e6) amplified.  With the dead band around 1 it tracks as the
    fixed-gain law does."""
    from dsmc_pin.references import SinusoidReference

    arm = _planar_chain(tmp_path / "chain60.urdf", 60)
    q0 = np.zeros(arm.n)
    ref = SinusoidReference.make(0.1 * np.ones(arm.n), 2.0, 0.0, q0)
    runs = {name: simulate(arm, make_controller(name, arm), ref, q0, duration=1.0, dt=2e-3)
            for name in ("dsmc", "dsmc-noadapt")}
    assert not runs["dsmc"].diverged and not runs["dsmc-noadapt"].diverged
    late = runs["dsmc"].t >= 0.5
    e = {k: np.abs(r.q - r.q_ref)[late].max() for k, r in runs.items()}
    assert e["dsmc"] <= 1.5 * e["dsmc-noadapt"] + 1e-3, e
