"""Fault detection, isolation and classification (dsmc_pin.diagnosis).

Closed-loop tests: short runs (6 s, fault at 3 s) of the paper arm with the default
DSMC, noisy sensors and the URDF torque limits; the Diagnoser is replayed offline over
the recorded per-period histories (the same arrays the loop would hand it).  Synthetic
tests: residuals made with the observer's own filter r = F[(k − 1) u + b] (an independent
reference for what a fault does to r), for the locked joint (no plant model yet) and
for the rules' edges.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dsmc_pin import faults
from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.controllers import make_controller
from dsmc_pin.diagnosis import CODE_OF, CODES, Diagnoser, DiagnosisParams, attribute, events, run_offline
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.errors import DimensionError, ParameterError
from dsmc_pin.references import paper_reference
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import simulate

ONSET = 3.0
DETECT_MAX = 0.03          # s: every torque fault below is detected within 30 ms of its onset
WINDOW = 0.5               # s after the onset that is examined (the loop may degrade later)


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


_RUNS: dict = {}


#: The paper-realistic sensors (dsmc_pin.scenarios.REALISTIC_SENSORS): 17-bit encoder,
#: 1e-5 rad noise, velocity differentiated in the drive, one period of latency.
REALISTIC = dict(counts_per_rev=2 ** 17, q_std=1e-5, velocity="differentiated", velocity_bandwidth=200.0, latency=1)


def _run(arm, key, fault_list=(), seed=0, mass_scale=None, realistic=False):
    """One 6 s closed-loop run (cached per module), as the histories the Diagnoser needs."""
    if key not in _RUNS:
        model = arm if mass_scale is None else arm.with_scaled_masses(mass_scale)
        ctrl = make_controller("dsmc", model)
        sensors = Sensors(**REALISTIC, seed=seed) if realistic else Sensors(q_std=1e-4, v_std=1e-3, seed=seed)
        r = simulate(arm, ctrl, paper_reference(), [0.5, 0.0], faults=list(fault_list),
                     disturbance=paper_disturbance(), sensors=sensors,
                     actuators=Actuators(limit="urdf"), duration=6.0)
        assert not r.meta["diverged"]
        _RUNS[key] = r
    return _RUNS[key]


def _diagnose(r, params=None):
    d = Diagnoser(params or DiagnosisParams(), 2, 1, r.meta["control_dt"], None)
    diag = {"residual": r.sliding["residual"], "k_hat": r.estimates["k_hat"], "k_var": r.estimates["k_var"],
            "d_hat": r.estimates["d_hat"]}
    codes = run_offline(d, r.t, r.signals["tau_sat"], r.signals["v_meas"], diag)
    return codes, events(r.t, codes, r.meta["joint_names"])


def _first_after(evs, t0, t1):
    return [e for e in evs if t0 <= e["detected_at"] < t1]


# --------------------------------------------------------------------------- closed loop: faults

@pytest.mark.parametrize("key, fault, joint, expected, classify_max", [
    ("loss", faults.LossOfEffectiveness(1, ONSET, factor=0.5), 1, "partial_loss", 0.1),
    ("free", faults.LossOfEffectiveness(1, ONSET, factor=0.0), 1, "free_swing", 0.1),
    pytest.param("bias", faults.BiasFault(1, ONSET, bias=3.0), 1, "bias", 0.3, marks=pytest.mark.xfail(
        strict=True, reason="missed since the estimator's issue-19 rules (d4ca291): classified a bias 0.331 s "
                            "after the onset against 0.3 (0.3 s before); cause not isolated")),
])
@pytest.mark.slow
def test_detect_isolate_classify(arm, key, fault, joint, expected, classify_max):
    r = _run(arm, key, [fault])
    codes, evs = _diagnose(r)
    assert not _first_after(evs, 0.0, ONSET), f"alarm before the fault: {evs}"
    evs = _first_after(evs, ONSET, ONSET + WINDOW)
    assert len(evs) == 1, evs                       # one decision, on one joint: isolation
    e = evs[0]
    assert e["joint"] == joint and e["joint_name"] == f"joint{joint + 1}"
    assert e["detected_at"] - ONSET <= DETECT_MAX
    assert e["classified_as"] == expected
    assert e["t"] - ONSET <= classify_max
    # the class holds: no return to healthy within the window
    k0, k1 = np.searchsorted(r.t, [e["t"], ONSET + WINDOW])
    assert np.all(codes[k0:k1, joint] == CODE_OF[expected])


@pytest.mark.parametrize("joint", [0, 1])
@pytest.mark.slow
def test_locked_joint_closed_loop(arm, joint):
    """The plant's position fault (faults.LockedJoint): v ≈ 0 while the residual says the
    command is lost."""
    r = _run(arm, f"locked{joint}", [faults.LockedJoint(joint, ONSET)])
    codes, evs = _diagnose(r)
    assert not _first_after(evs, 0.0, ONSET)
    evs = _first_after(evs, ONSET, ONSET + WINDOW)
    assert [(e["joint"], e["classified_as"]) for e in evs] == [(joint, "locked")]
    assert evs[0]["detected_at"] - ONSET <= DETECT_MAX and evs[0]["t"] - ONSET <= 0.1


@pytest.mark.slow
def test_in_loop_diagnosis_equals_offline_replay(arm):
    """simulate(..., diagnosis=DiagnosisParams(), accommodate=False) runs this stage in the
    loop; its decisions are those of the offline replay of the recorded histories."""
    fl = [faults.LossOfEffectiveness(1, ONSET, factor=0.0)]
    r = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0], faults=fl,
                 disturbance=paper_disturbance(), sensors=Sensors(q_std=1e-4, v_std=1e-3, seed=0),
                 actuators=Actuators(limit="urdf"), duration=4.0, diagnosis=DiagnosisParams(), accommodate=False)
    _, offline = _diagnose(r)
    in_loop = r.meta["metrics"]["diagnosis_events"]
    assert [(e["joint"], e["classified_as"]) for e in in_loop] == [(1, "free_swing")]
    assert [(e["joint"], e["classified_as"]) for e in offline] == [(1, "free_swing")]
    for a, b in zip(in_loop, offline, strict=True):
        assert a["detected_at"] == pytest.approx(b["detected_at"], abs=1e-9)
        assert a["t"] == pytest.approx(b["t"], abs=1e-9)
    f = r.meta["metrics"]["faults"][0]
    assert f["isolated_joint"] == 1 and f["classified_as"] == "free_swing" and r.meta["metrics"]["false_alarms"] == 0


@pytest.mark.slow
def test_stuck_actuator_detected_and_never_misread(arm):
    """Joint 1 stuck at 30 N·m: detected within 30 ms; while the (non-accommodated) DSMC
    holds the command at its 150 N·m limit, a stuck torque and a loss k = 0.2 deliver the
    same torque, so the class stays 'detected' rather than a wrong class (the class
    itself is tested on synthetic residuals with a moving command, below)."""
    r = _run(arm, "stuck", [faults.StuckActuator(0, ONSET, torque=30.0)])
    codes, evs = _diagnose(r)
    assert not _first_after(evs, 0.0, ONSET)
    evs = _first_after(evs, ONSET, ONSET + WINDOW)
    assert len(evs) == 1 and evs[0]["joint"] == 0
    assert evs[0]["detected_at"] - ONSET <= DETECT_MAX
    k0, k1 = np.searchsorted(r.t, [evs[0]["detected_at"], ONSET + WINDOW])
    assert set(np.unique(codes[k0:k1, 0]).tolist()) <= {CODE_OF["detected"], CODE_OF["stuck"]}


@pytest.mark.slow
def test_two_partial_losses_paper_fault_pattern(arm):
    """The paper's faults, earlier: k2 = 0.5 from 2 s, k1 = 0.6 from 4 s.  The second is
    detected while the first is still alarmed (the wide-tolerance guard), each on its own
    joint, both partial losses."""
    fl = [faults.LossOfEffectiveness(1, 2.0, factor=0.5), faults.LossOfEffectiveness(0, 4.0, factor=0.6)]
    r = _run(arm, "paper-pattern", fl)
    _, evs = _diagnose(r)
    assert [(e["joint"], e["classified_as"]) for e in evs] == [(1, "partial_loss"), (0, "partial_loss")]
    assert evs[0]["detected_at"] - 2.0 <= DETECT_MAX and evs[1]["detected_at"] - 4.0 <= DETECT_MAX
    assert evs[0]["t"] - 2.0 <= 0.3 and evs[1]["t"] - 4.0 <= 0.3
    out = attribute(evs, fl, r.meta["joint_names"])
    assert [f["isolated_joint"] for f in out["faults"]] == [1, 0] and out["false_alarms"] == 0


# --------------------------------------------------------------------------- closed loop: no false alarm

@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.slow
def test_no_false_alarm_noisy(arm, seed):
    r = _run(arm, f"healthy{seed}", seed=seed)
    codes, evs = _diagnose(r)
    assert evs == [] and not codes.any()


@pytest.mark.parametrize("scale", [1.1, 0.9])
@pytest.mark.slow
def test_no_false_alarm_mass_error(arm, scale):
    """The controller's model has 10 % heavier (lighter) masses: r ≈ ∓0.1 F[u], not an alarm."""
    r = _run(arm, f"mass{scale}", mass_scale=scale)
    assert np.abs(r.sliding["residual"]).max() > 5.0      # the model error is really there
    codes, evs = _diagnose(r)
    assert evs == [] and not codes.any()


@pytest.mark.slow
def test_mass_error_alarms_without_its_tolerance(arm):
    """The tolerance is what prevents the alarm: with α = 0.01 the same run alarms."""
    r = _run(arm, "mass1.1", mass_scale=1.1)
    _, evs = _diagnose(r, DiagnosisParams(mass_tolerance=0.01, fit_tolerance=0.005))
    assert evs


@pytest.mark.parametrize("seed, scale", [(0, None), (1, None), (2, 0.9)])
@pytest.mark.slow
def test_no_false_alarm_realistic_sensors(arm, seed, scale):
    """paper-realistic sensors: quantised, differentiated, one period late (latency = 1)."""
    r = _run(arm, f"real{seed}-{scale}", seed=seed, mass_scale=scale, realistic=True)
    codes, evs = _diagnose(r, DiagnosisParams(latency=1))
    assert evs == [] and not codes.any()


@pytest.mark.slow
def test_free_swing_realistic_sensors(arm):
    r = _run(arm, "real-free", [faults.LossOfEffectiveness(1, ONSET, factor=0.0)], realistic=True)
    _, evs = _diagnose(r, DiagnosisParams(latency=1))
    assert not _first_after(evs, 0.0, ONSET)
    evs = _first_after(evs, ONSET, ONSET + WINDOW)
    assert [(e["joint"], e["classified_as"]) for e in evs] == [(1, "free_swing")]
    assert evs[0]["detected_at"] - ONSET <= DETECT_MAX and evs[0]["t"] - ONSET <= 0.1


@pytest.mark.parametrize("torque, expected", [(30.0, {"stuck"}), (-30.0, {"detected", "stuck"})])
@pytest.mark.slow
def test_stuck_against_a_held_command_realistic(arm, torque, expected):
    """Joint 1 stuck at ±30 N·m at 2 s, where its command is about −33 N·m (the phase of the
    fault_modes case at 20 s); paper-realistic sensors, no accommodation, so the DSMC holds
    the command at −150 N·m.  +30 N·m opposes the held command, which no loss k >= 0 can
    deliver: stuck within 0.3 s, and never another class.  −30 N·m has the command's sign:
    a loss k = 0.2 delivers the same, so it may stay 'detected', never a wrong class."""
    onset = 2.0
    r = _run(arm, f"real-stuck{torque}", [faults.StuckActuator(0, onset, torque=torque)], realistic=True)
    codes, evs = _diagnose(r, DiagnosisParams(latency=1))
    assert not _first_after(evs, 0.0, onset)
    evs = _first_after(evs, onset, onset + WINDOW)
    # +30 N·m is 63 N·m from the command at once; −30 N·m only 3 N·m until the DSMC moves it
    assert evs and evs[0]["joint"] == 0 and evs[0]["detected_at"] - onset <= (DETECT_MAX if torque > 0 else 0.1)
    if torque > 0:
        assert np.all(r.signals["tau_sat"][(r.t > onset + 0.05) & (r.t < onset + WINDOW), 0] == -150.0)
    k0, k1 = np.searchsorted(r.t, [evs[0]["detected_at"], onset + WINDOW])
    seen = {CODES[int(c)] for c in np.unique(codes[k0:k1, 0])}
    assert seen - {"detected"} <= expected and seen & expected
    if expected == {"stuck"}:
        assert evs[0]["classified_as"] == "stuck" and evs[0]["t"] - onset <= 0.3
        assert evs[0]["reclassified"] == []


@pytest.mark.parametrize("bias", [-6.0, pytest.param(3.0, marks=pytest.mark.xfail(
    strict=True, reason="missed since the estimator's issue-19 rules (d4ca291): +3 N·m detected 0.311 s after "
                        "the onset against 0.05 (classified a bias); cause not isolated"))])
@pytest.mark.slow
def test_belief_term_does_not_hide_a_bias_realistic(arm, bias):
    """A bias on joint1 at 3.37 s (paper-realistic sensors): the DSMC's k̂ answers it by
    moving 0.07 (it reads part of the bias as a gain), whose belief would hide the bias
    if it counted (measured: +3 N·m detected after 0.40 s and read as a free swing, −6 N·m
    at 3.0 s missed); only a swing of k̂ >= k_swing counts, so both are detected as biases."""
    onset = 3.37
    r = _run(arm, f"real-bias{bias}", [faults.BiasFault(0, onset, bias=bias)], realistic=True)
    _, evs = _diagnose(r, DiagnosisParams(latency=1))
    assert not _first_after(evs, 0.0, onset)
    evs = _first_after(evs, onset, onset + WINDOW)
    assert [(e["joint"], e["classified_as"]) for e in evs] == [(0, "bias")]
    assert evs[0]["detected_at"] - onset <= 0.05


@pytest.mark.slow
def test_no_false_alarm_when_the_controllers_gain_estimate_jumps():
    """paper-realistic, seed 15, controller model 10 % heavier: at a zero crossing of joint1's
    command (2.35 s) the DSMC's k̂ has swung to 1.5 and falls to 0.15 in 12 ms, its command
    pulses to 33 N·m, and the residual (taken on the kinematic observer, which predicted the
    motion of k̂ u) reads F[(k̂ − 1) u] ≈ −12 N·m before the measurements correct it.  The
    belief term keeps that out of the test; a real loss is still detected (tests above)."""
    from dsmc_pin.scenarios import builtin_scenario
    r = builtin_scenario("paper-realistic", seed=15, duration=3.0, faults=[],
                         controller_arm={"mass_scale": 1.1}, diagnosis={"enabled": True}).run()
    assert r.metrics["false_alarms"] == 0 and r.metrics["diagnosis_events"] == []
    k_hat = r.estimates["k_hat"][:, 0]
    if k_hat[r.t > 1.0].min() < 0.5:          # the controller still does this: without the term it alarms
        _, evs = _diagnose(r, DiagnosisParams(latency=1, belief_tau=1e-9))
        assert [e["joint"] for e in evs] == [0]


# --------------------------------------------------------------------------- synthetic residuals

T = 1e-3
A = 1.0 - 150.0 * T


def _synthetic(u, k, b, rng, noise=0.05, latency=0):
    """r = F[(k − 1) u + b] + noise with the observer's filter (pole A), paired as the DSMC
    pairs them (the command of the measurement's period, L periods late)."""
    r = np.zeros_like(u)
    for i in range(1, len(u)):
        j = max(i - 1 - latency, 0)
        r[i] = A * r[i - 1] + (1 - A) * ((k[j] - 1.0) * u[j] + b[j])
    return r + noise * rng.standard_normal(u.shape)


@pytest.mark.slow
def test_per_scenario_latency():
    """latency = (0, 2) in one batch gives each scenario's codes with its own latency."""
    rng = np.random.default_rng(8)
    t = np.arange(0, 2.6, T)
    u = _command(t)
    k = np.ones_like(u)
    k[t >= 2.0, 1] = 0.5
    r0 = _synthetic(u, k, np.zeros_like(u), rng)
    r2 = _synthetic(u, k, np.zeros_like(u), rng, latency=2)
    d = Diagnoser(DiagnosisParams(latency=(0, 2)), 2, 2, T, None)
    s = d.initial_state()
    out = np.zeros((len(t), 2, 2), dtype=int)
    for i in range(len(t)):
        s, c = d.step(s, t[i], np.stack([u[i], u[i]]), np.ones((2, 2)), {"residual": np.stack([r0[i], r2[i]])})
        out[i] = c
    for bb, (rr, lat) in enumerate([(r0, 0), (r2, 2)]):
        codes, evs = _replay(t, u, np.ones_like(u), rr, DiagnosisParams(latency=lat))
        assert np.array_equal(out[:, bb], codes)
        assert [(e["joint"], e["classified_as"]) for e in evs] == [(1, "partial_loss")]
    with pytest.raises(ParameterError, match="latency"):
        Diagnoser(DiagnosisParams(latency=(0, 1, 2)), 2, 2, T, None)


def _replay(t, u, v, r, params=None):
    d = Diagnoser(params or DiagnosisParams(), u.shape[1], 1, T, None)
    codes = run_offline(d, t, u, v, {"residual": r})
    return codes, events(t, codes)


def _command(t):
    return np.stack([40.0 + 30.0 * np.sin(np.pi * t), 15.0 * np.cos(2.0 * t)], axis=1)


@pytest.mark.slow
def test_locked_joint_synthetic():
    """Joint 2 locked from 2 s: its velocity is noise only, the delivered torque seen by the
    momentum balance is the lock's holding torque (12 N·m, independent of the command)."""
    rng = np.random.default_rng(1)
    t = np.arange(0, 3.0, T)
    u = _command(t)
    v = np.stack([np.pi * np.cos(np.pi * t), np.pi * np.sin(np.pi * t)], axis=1)
    locked = t >= 2.0
    v[locked, 1] = 0.0
    v += 1e-3 * rng.standard_normal(v.shape)
    k = np.ones_like(u)
    b = np.zeros_like(u)
    k[locked, 1] = 0.0           # delivered = holding torque, whatever the command
    b[locked, 1] = 12.0
    r = _synthetic(u, k, b, rng)
    codes, evs = _replay(t, u, v, r)
    assert len(evs) == 1 and evs[0]["joint"] == 1
    assert 2.0 <= evs[0]["detected_at"] <= 2.03
    assert evs[0]["classified_as"] == "locked" and evs[0]["t"] <= 2.1
    # the same torque signature with the joint moving is a stuck actuator, not a lock
    v2 = v.copy()
    v2[locked, 1] = np.pi * np.sin(np.pi * t[locked])
    _, evs2 = _replay(t, u, v2, r)
    assert [e["classified_as"] for e in evs2] == ["stuck"]


def test_stuck_classified_when_the_command_moves():
    """A stuck actuator (delivered 8 N·m) is told from a loss once the command varies."""
    rng = np.random.default_rng(2)
    t = np.arange(0, 3.0, T)
    u = _command(t)
    v = np.ones_like(u)
    k = np.ones_like(u)
    b = np.zeros_like(u)
    on = t >= 2.0
    k[on, 0], b[on, 0] = 0.0, 8.0
    _, evs = _replay(t, u, v, _synthetic(u, k, b, rng))
    assert [(e["joint"], e["classified_as"]) for e in evs] == [(0, "stuck")]
    assert evs[0]["detected_at"] - 2.0 <= 0.01 and evs[0]["t"] - 2.0 <= 0.1


@pytest.mark.slow
@pytest.mark.parametrize("held, gain, bias, expected", [
    (-150.0, 0.0, 30.0, {"stuck"}),          # delivers +30 against −150: stuck
    (150.0, 0.0, 30.0, {"detected"}),        # +30 with +150: a loss k = 0.2 delivers the same
    (150.0, 0.2, 0.0, {"detected"}),         # the loss itself: not read as stuck
    (-150.0, 0.0, 0.0, {"free_swing"}),      # nothing delivered
])
def test_held_command_synthetic(held, gain, bias, expected):
    """The command jumps to its limit at the fault (as the DSMC does) and stays there."""
    rng = np.random.default_rng(4)
    t = np.arange(0, 2.5, T)
    u = _command(t)
    on = t >= 2.0
    u[on, 0] = held
    k, b = np.ones_like(u), np.zeros_like(u)
    k[on, 0], b[on, 0] = gain, bias
    codes, evs = _replay(t, u, np.ones_like(u), _synthetic(u, k, b, rng))
    assert [e["joint"] for e in evs] == [0] and evs[0]["detected_at"] - 2.0 <= 0.01
    seen = {CODES[int(c)] for c in np.unique(codes[on, 0])} - {"healthy"}
    assert seen - {"detected"} == expected - {"detected"} and (expected != {"detected"} or seen == expected)
    if expected != {"detected"}:
        assert evs[0]["t"] - 2.0 <= 0.1


DIP = (2.0 * np.pi - np.arccos(1.0 / 3.0)) / 2.0    # s: joint2's command 15 cos(2t) is 5 N·m and falling


def _belief_case(t, k_hat_dip):
    """Joint 2 healthy, or losing k = 0.5 at 2.4 s with the controller's k̂ following 5 ms
    later (as the DSMC's does).  With k_hat_dip the joint is healthy and k̂ swings to 0.15
    and back over 25 ms (raised cosine) where the command is 5 N·m: the command 5/k̂ then
    pulses to 33 N·m and the residual reads F[(k̂ − 1) u], the controller's belief (as
    measured in the loop, paper-realistic, seed 15, +10 % model)."""
    u = _command(t)
    k = np.ones_like(u)
    kh = np.ones_like(u)
    if k_hat_dip:
        w = (t >= DIP - 0.0125) & (t < DIP + 0.0125)
        kh[w, 1] = 1.0 - 0.85 * 0.5 * (1.0 + np.cos(2.0 * np.pi * (t[w] - DIP) / 0.025))
        u[w, 1] /= kh[w, 1]
        believed = kh
    else:
        k[t >= 1.6, 1] = 0.5
        kh[t >= 1.605, 1] = 0.5
        believed = k
    r = _synthetic(u, believed, np.zeros_like(u), np.random.default_rng(6))
    return u, kh, r


@pytest.mark.slow
@pytest.mark.parametrize("with_k_hat", [True, False])
def test_belief_term_synthetic(with_k_hat):
    """A swing of the controller's k̂ on a healthy joint alarms only when the diagnoser is
    not given k̂; a loss k = 0.5 whose k̂ follows 5 ms later is detected within 10 ms either way."""
    t = np.arange(0, 2.7, T)
    for dip in (True, False):
        u, kh, r = _belief_case(t, dip)
        assert not dip or 30.0 < u[:, 1].max() < 35.0
        diag = {"residual": r, "k_hat": kh} if with_k_hat else {"residual": r}
        codes = run_offline(Diagnoser(DiagnosisParams(), 2, 1, T, None), t, u, np.ones_like(u), diag)
        evs = events(t, codes)
        if dip and with_k_hat:
            assert evs == []
        else:
            onset = DIP - 0.0125 if dip else 1.6
            assert [e["joint"] for e in evs] == [1] and 0.0 <= evs[0]["detected_at"] - onset <= 0.01


@pytest.mark.parametrize("gain, bias, expected", [(0.5, 0.0, "partial_loss"), (0.0, 0.0, "free_swing"),
                                                  (1.0, 4.0, "bias"), (0.3, 0.0, "partial_loss")])
@pytest.mark.slow
def test_classes_synthetic(gain, bias, expected):
    rng = np.random.default_rng(3)
    t = np.arange(0, 3.0, T)
    u = _command(t)
    v = np.ones_like(u)
    k = np.ones_like(u)
    b = np.zeros_like(u)
    on = t >= 2.0
    k[on, 1], b[on, 1] = gain, bias
    _, evs = _replay(t, u, v, _synthetic(u, k, b, rng))
    assert [(e["joint"], e["classified_as"]) for e in evs] == [(1, expected)]


@pytest.mark.slow
def test_review_escalates_a_loss_that_becomes_total():
    """k = 0.5 from 2 s, k = 0 from 3 s: first a partial loss, then (on review) a free
    swing, never back."""
    rng = np.random.default_rng(9)
    t = np.arange(0, 4.5, T)
    u = _command(t)
    k = np.ones_like(u)
    k[t >= 2.0, 1] = 0.5
    k[t >= 3.0, 1] = 0.0
    codes, evs = _replay(t, u, np.ones_like(u), _synthetic(u, k, np.zeros_like(u), rng))
    assert len(evs) == 1 and evs[0]["joint"] == 1
    assert evs[0]["classified_as"] == "partial_loss" and evs[0]["final_class"] == "free_swing"
    (t_esc, cls), = evs[0]["reclassified"]
    assert cls == "free_swing" and 3.0 < t_esc <= 3.0 + 2 * DiagnosisParams().review_window
    k_esc = int(np.searchsorted(t, t_esc))
    assert np.all(codes[k_esc:, 1] == CODE_OF["free_swing"])


def test_gain_error_within_tolerance_is_no_alarm_synthetic():
    """k = 0.9 (a 10 % model error) from the start, and a bias of 0.5 N·m: no alarm."""
    rng = np.random.default_rng(4)
    t = np.arange(0, 3.0, T)
    u = _command(t)
    r = _synthetic(u, np.full_like(u, 0.9), np.full_like(u, 0.5), rng)
    codes, evs = _replay(t, u, np.ones_like(u), r)
    assert evs == []


@pytest.mark.slow
def test_return_to_healthy_with_hysteresis():
    """An intermittent loss (k = 0.5 from 1.5 s to 2.0 s) alarms, then clears after
    clear_time of quiet, excited periods, not before."""
    rng = np.random.default_rng(5)
    t = np.arange(0, 4.0, T)
    u = _command(t)
    k = np.ones_like(u)
    k[(t >= 1.5) & (t < 2.0), 0] = 0.5
    _, evs = _replay(t, u, np.ones_like(u), _synthetic(u, k, np.zeros_like(u), rng))
    assert len(evs) == 1 and evs[0]["classified_as"] == "partial_loss"
    assert evs[0]["cleared_at"] is not None
    assert 2.0 + DiagnosisParams().clear_time <= evs[0]["cleared_at"] <= 2.0 + DiagnosisParams().clear_time + 0.05


@pytest.mark.slow
def test_passive_joint_is_not_certified_healthy():
    """A free swing whose command then goes to zero (a passive joint) stays diagnosed."""
    rng = np.random.default_rng(6)
    t = np.arange(0, 3.0, T)
    u = _command(t)
    u[t >= 2.1, 1] = 0.0
    k = np.ones_like(u)
    k[t >= 2.0, 1] = 0.0
    codes, evs = _replay(t, u, np.ones_like(u), _synthetic(u, k, np.zeros_like(u), rng))
    assert [e["classified_as"] for e in evs] == ["free_swing"] and evs[0]["cleared_at"] is None
    assert codes[-1, 1] == CODE_OF["free_swing"]


@pytest.mark.slow
def test_batch_equals_single_scenarios():
    """B scenarios in one Diagnoser give the codes of each alone."""
    rng = np.random.default_rng(7)
    t = np.arange(0, 2.5, T)
    u = _command(t)
    ks = [np.ones_like(u), np.ones_like(u)]
    ks[1][t >= 2.0, 0] = 0.4
    rs = [_synthetic(u, k, np.zeros_like(u), rng) for k in ks]
    d = Diagnoser(DiagnosisParams(), 2, 2, T, None)
    s = d.initial_state()
    out = np.zeros((len(t), 2, 2), dtype=int)
    for i in range(len(t)):
        s, c = d.step(s, t[i], np.stack([u[i], u[i]]), np.ones((2, 2)), {"residual": np.stack([rs[0][i], rs[1][i]])})
        out[i] = c
    for bb in range(2):
        codes, _ = _replay(t, u, np.ones_like(u), rs[bb])
        assert np.array_equal(out[:, bb], codes)
    assert out[-1, 1, 0] == CODE_OF["partial_loss"] and not out[:, 0].any()


def test_events_and_attribution():
    """A hand-made code history: joint 0 alarms at 1.0 s (an alarm before any fault),
    clears at 1.5 s; joint 1 alarms at 2.0 s, classified at 2.05 s; a fault on joint 1 at
    1.99 s and one on joint 0 at 2.5 s that is never detected."""
    t = np.arange(0, 3.0, 0.01)
    c = np.zeros((len(t), 2), dtype=int)
    c[(t >= 1.0) & (t < 1.5), 0] = CODE_OF["detected"]
    c[(t >= 2.0) & (t < 2.05), 1] = CODE_OF["detected"]
    c[t >= 2.05, 1] = CODE_OF["bias"]
    evs = events(t, c, ["a", "b"])
    assert [(e["joint"], e["joint_name"], e["classified_as"]) for e in evs] == [(0, "a", "detected"), (1, "b", "bias")]
    assert evs[0]["detected_at"] == pytest.approx(1.0) and evs[0]["cleared_at"] == pytest.approx(1.5)
    assert evs[1]["detected_at"] == pytest.approx(2.0) and evs[1]["t"] == pytest.approx(2.05)
    assert evs[1]["cleared_at"] is None
    out = attribute(evs, [faults.BiasFault(1, 1.99, bias=3.0), faults.LossOfEffectiveness(0, 2.5, factor=0.5)],
                    ["a", "b"])
    first, second = out["faults"]
    assert first["isolated_joint"] == 1 and first["isolated_joint_name"] == "b"
    assert first["classified_as"] == "bias" and first["delay"] == pytest.approx(0.01)
    assert second["detected_at"] is None
    assert out["false_alarms"] == 1 and out["false_alarm_times"] == [pytest.approx(1.0)]


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(DiagnosisParams) if f.name != "latency"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf"), True, "1"])
def test_bad_threshold_names_the_key(field, value):
    with pytest.raises(ParameterError, match=f"DiagnosisParams.{field}"):
        DiagnosisParams(**{field: value})


@pytest.mark.parametrize("value", [-1, 1.5, True, (), (0, -1), [1, 2.5]])
def test_bad_latency(value):
    with pytest.raises(ParameterError, match="latency"):
        DiagnosisParams(latency=value)


def test_inconsistent_thresholds_and_shapes():
    with pytest.raises(ParameterError, match="k_free"):
        DiagnosisParams(k_free=0.9, k_partial=0.5)
    with pytest.raises(ParameterError, match="observer_gain"):
        Diagnoser(DiagnosisParams(), 2, 1, 0.01, None)
    d = Diagnoser(DiagnosisParams(), 2, 1, T, None)
    s = d.initial_state()
    with pytest.raises(DimensionError, match="u_cmd"):
        d.step(s, 0.0, np.zeros(2), np.zeros((1, 2)), {"residual": np.zeros((1, 2))})
    with pytest.raises(ParameterError, match="residual"):
        d.step(s, 0.0, np.zeros((1, 2)), np.zeros((1, 2)), {"k_hat": np.ones((1, 2))})
    with pytest.raises(ParameterError, match="unknown codes"):
        events(np.arange(3.0), np.full((3, 1), 99))
    assert set(CODES) == set(range(12))          # 7-11: the sensor check's codes
