"""The batched lockstep engine against single-scenario runs, and its hot-path shortcuts
against the plain definitions they replace.

A batch of B >= 8 scenarios goes through Pinocchio's OpenMP ``abaInParallel`` /
``rneaInParallel``; a single scenario calls ``pinocchio.aba`` / ``rnea`` directly.
``abaInParallel`` evaluates ABA in Pinocchio's WORLD convention and ``pin.aba`` in the
LOCAL one, so the two paths differ by rounding, about 1e-14 per ABA call; RNEA is the
same on both paths.  Everything else (references, disturbances, noise, faults,
controller arithmetic, metrics) is element-wise identical on both paths.

Agreement is measured per array as max |x_batch − x_alone| / max(1, max |x_alone|).
Measured over the 1 s runs below (2026-12, paper arm, dt = 1 ms): <= 5e-13 for every
array (q, q̇ ~1e-14; σ, û_d ~5e-13, σ being a backward difference of q̇ over one
control period); the tests require ``BOUND`` = 1e-9.  Batches of fewer than 8
scenarios and different thread counts agree exactly.
"""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from dsmc_pin.controllers import make_controller
from dsmc_pin.disturbances import (
    CallableDisturbance,
    ConstantDisturbance,
    RandomDisturbance,
    SensorNoise,
    SinusoidDisturbance,
    SumDisturbance,
    disturbance_table,
    paper_disturbance,
    stack_disturbances,
)
from dsmc_pin.faults import BiasFault, DriftFault, FaultBank, IntermittentFault, LossOfEffectiveness, StuckActuator
from dsmc_pin.metrics import MetricsAccumulator
from dsmc_pin.references import ConstantReference, SinusoidReference, reference_table, stack_references
from dsmc_pin.sensors import SensorBank
from dsmc_pin.simulation import Case, SimOptions, simulate_batch

#: Agreement required between a scenario run in a batch and run alone, relative to each
#: array's largest magnitude (module doc).  Measured: <= 5e-13.
BOUND = 1e-9
OPTS = SimOptions(duration=1.0, dt=1e-3)
ARRAYS = ("q", "v", "q_ref", "v_ref", "tau_cmd", "tau_applied", "disturbance")


def _faults(b: int):
    kinds = [
        [],
        [LossOfEffectiveness(1, 0.3, factor=0.5)],
        [StuckActuator(0, 0.5, torque=3.0, end=0.8)],
        [BiasFault(1, 0.2, bias=2.0)],
        [IntermittentFault(0, 0.1, factor=0.3, period=0.2, duty=0.4)],
        [DriftFault(1, 0.4, rate=0.5, floor=0.2)],
        [LossOfEffectiveness(0, 0.3, factor=0.6), BiasFault(0, 0.6, bias=-1.0)],
    ]
    return kinds[b % len(kinds)]


def _disturbance(b: int):
    return [paper_disturbance(), SinusoidDisturbance.make([0.2, 0.4], 2.0 + b, 0.3),
            ConstantDisturbance(np.array([0.1 * b, -0.2])), None,
            SumDisturbance([paper_disturbance(), RandomDisturbance([0.2, 0.1], seed=b)]),
            CallableDisturbance(lambda t, b=b: np.array([0.1 * np.cos(b * t), 0.0]), 2)][b % 6]


def _cases(arm, controller: str, B: int, constant_reference: bool = False):
    rng = np.random.default_rng(7)
    cases = []
    for b in range(B):
        gains = {"dsmc": {"lam_e": 6.0 + b % 4, "rho1": 40.0 + 5 * (b % 3)},
                 "smc-sat": {"lam": 15.0 + b % 5, "k": 10.0 + b}}.get(controller, {})
        if constant_reference and b % 4 == 3:
            ref = ConstantReference(np.array([0.4, -0.2 * b]))
        else:
            ref = SinusoidReference.make([1.0, 0.5 + 0.1 * (b % 3)], np.pi * (1 + 0.1 * b), [np.pi / 2, 0.1 * b],
                                         [0.0, 0.05 * b])
        noise = SensorNoise([1e-4, 2e-4], [1e-3, 2e-3], seed=100 + b) if b % 2 else None
        cases.append(Case(make_controller(controller, arm, **gains), ref,
                          np.array([0.5, 0.0]) + rng.normal(0, 0.1, 2), rng.normal(0, 0.1, 2),
                          _faults(b), _disturbance(b), noise, True, {"b": b}))
    return cases


def _diverging(arm, controller: str) -> Case:
    """A scenario whose joint 0 is stuck at 1e6 N·m from 0.1 s: it leaves v_max within ms."""
    return Case(make_controller(controller, arm), SinusoidReference.make([1.0, 1.0], np.pi, [np.pi / 2, 0.0]),
                np.array([0.5, 0.0]), None, [StuckActuator(0, 0.1, torque=1e6)], paper_disturbance(), None, True)


def _alone(arm, case: Case, opts=OPTS):
    return simulate_batch(arm, [dataclasses.replace(case)], opts)[0]


def _max_difference(r_batch, r_single) -> float:
    """Largest difference over every recorded array, relative to the array's magnitude."""
    assert r_batch.t.shape == r_single.t.shape
    np.testing.assert_array_equal(r_batch.t, r_single.t)
    np.testing.assert_array_equal(r_batch.fault_active, r_single.fault_active)
    pairs = [(getattr(r_batch, k), getattr(r_single, k)) for k in ARRAYS]
    for group in ("estimates", "sliding"):
        a, b = getattr(r_batch, group), getattr(r_single, group)
        assert a.keys() == b.keys()
        pairs += [(a[k], b[k]) for k in a]
    return max(float(np.abs(x - y).max()) / max(1.0, float(np.abs(y).max())) for x, y in pairs)


@pytest.fixture
def parallel_calls(monkeypatch):
    """Counts the calls of Pinocchio's OpenMP routines, and records each run's plan
    (dsmc_pin.loop.plan: compiled or Python-driven, and on how many threads)."""
    from dsmc_pin import engine

    calls = []
    for name in ("abaInParallel", "rneaInParallel"):
        original = getattr(pin, name)

        def spy(*args, _orig=original, _name=name):
            calls.append(_name)
            return _orig(*args)

        monkeypatch.setattr(pin, name, spy)
    plans = []
    original_plan = engine.plan

    def plan_spy(*args, **kwargs):
        plans.append(original_plan(*args, **kwargs))
        return plans[-1]

    monkeypatch.setattr(engine, "plan", plan_spy)
    return calls, plans


@pytest.mark.parametrize("controller,constant_reference", [("dsmc", False), ("smc-sat", True)])
@pytest.mark.slow
def test_batch_equals_single_runs_and_retires_the_diverging_one(paper_arm, parallel_calls, controller,
                                                                constant_reference):
    cases = _cases(paper_arm, controller, 11, constant_reference)
    cases.insert(4, _diverging(paper_arm, controller))
    calls, plans = parallel_calls
    batch = simulate_batch(paper_arm, cases, OPTS, threads=2)
    from dsmc_pin import native

    if native.AVAILABLE:     # B = 12 in the compiled loop on 2 threads, Pinocchio through the bridge
        # (the pool's RNEA only at set-up: the controller's first momentum; none per period)
        assert plans[0].compiled and plans[0].workers == 2, plans
        assert "abaInParallel" not in calls and len(calls) <= 2, calls
    else:                    # without the bridge, Pinocchio's OpenMP routines on the pool
        assert "abaInParallel" in calls and "rneaInParallel" in calls
    worst = 0.0
    for i, (case, out) in enumerate(zip(cases, batch, strict=True)):
        alone = _alone(paper_arm, case)
        if i == 4:
            assert out.diverged and alone.diverged
            assert out.diverged_time == alone.diverged_time and 0.1 < out.diverged_time < 0.2
            assert out.diverged_reason == alone.diverged_reason and "exceeded" in out.diverged_reason
            assert out.metrics["diverged"] and out.result.meta["diverged_time"] == out.diverged_time
            # Samples stop at the last control period the scenario was alive.
            assert out.result.t[-1] < out.diverged_time <= out.result.t[-1] + 1e-3 + 1e-12
            continue    # its trajectory explodes: only when and why it was retired compare
        assert not out.diverged and out.diverged_time is None and out.diverged_reason is None
        worst = max(worst, _max_difference(out.result, alone.result))
        for key in ("rms_error", "max_abs_torque", "steady_max_error", "torque_total_variation"):
            if alone.metrics[key] is None:      # e.g. steady_max_error of a run shorter than 2 s
                assert out.metrics[key] is None, key
                continue
            np.testing.assert_allclose(out.metrics[key], alone.metrics[key], rtol=BOUND, atol=BOUND)
        assert [f["recovery_time"] is None for f in out.metrics["faults"]] == \
               [f["recovery_time"] is None for f in alone.metrics["faults"]]
    assert worst <= BOUND, worst


@pytest.mark.slow
def test_small_batches_and_thread_counts_give_identical_numbers(paper_arm):
    """B < 8 runs Pinocchio's single-state functions: bit for bit the single runs.
    The OpenMP path gives the same numbers on 1 and 2 threads."""
    cases = _cases(paper_arm, "dsmc", 4)
    opts = SimOptions(duration=0.7, dt=1e-3)
    for case, out in zip(cases, simulate_batch(paper_arm, cases, opts), strict=True):
        assert _max_difference(out.result, _alone(paper_arm, case, opts).result) == 0.0
    cases = _cases(paper_arm, "dsmc", 9)
    one = simulate_batch(paper_arm, cases, opts, threads=1)
    two = simulate_batch(paper_arm, cases, opts, threads=2)
    for a, b in zip(one, two, strict=True):
        assert _max_difference(a.result, b.result) == 0.0


@pytest.mark.slow
def test_unrecorded_batch_keeps_metrics_only(paper_arm):
    cases = _cases(paper_arm, "dsmc", 8)
    recorded = simulate_batch(paper_arm, cases, OPTS)
    for c in cases[::2]:
        c.record = False
    some = simulate_batch(paper_arm, cases, OPTS)       # the recorder gathers the recorded rows
    for c in cases:
        c.record = False
    bare = simulate_batch(paper_arm, cases, OPTS)
    nothing = simulate_batch(paper_arm, _cases(paper_arm, "dsmc", 8), dataclasses.replace(OPTS, record_every=0))
    for i, (a, s, b, z) in enumerate(zip(recorded, some, bare, nothing, strict=True)):
        assert b.result is None and a.result is not None
        # record_every = 0: a result with the metrics and no samples (never None)
        assert z.result is not None and z.result.t.shape == (0,) and z.result.metrics == z.metrics
        assert (s.result is None) == (i % 2 == 0)
        if s.result is not None:
            assert _max_difference(s.result, a.result) == 0.0
        for o in (s, b, z):
            assert a.metrics == {**o.metrics, "wall_time_s": a.metrics["wall_time_s"]}


@pytest.mark.slow
def test_record_every_and_control_period(paper_arm):
    """Sub-sampled recording and a control period of 3 plant steps, batched and alone."""
    opts = SimOptions(duration=0.72, dt=1e-3, control_dt=3e-3, record_every=4, integrator="euler")
    cases = _cases(paper_arm, "dsmc", 8)
    for case, out in zip(cases, simulate_batch(paper_arm, cases, opts), strict=True):
        alone = _alone(paper_arm, case, opts)
        assert out.result.t.shape == (60,)
        np.testing.assert_array_equal(out.result.t, np.arange(60) * 4 * 3e-3)
        assert _max_difference(out.result, alone.result) <= BOUND


# ---------------------------------------------------------------- hot-path shortcuts vs definitions
def test_signal_tables_equal_per_time_evaluation():
    times = np.arange(0, 3000) * 1e-3 + 0.5 * 1e-3
    refs = [SinusoidReference.make([1.0, 0.5], [np.pi, 2.0], [0.1, 0.2], [0.0, 0.3]),
            SinusoidReference.make([0.2, 0.1], 3.0, 0.0)]
    for ref in (refs[0], stack_references(refs), stack_references([refs[0], ConstantReference([0.1, 0.2])])):
        table = reference_table(ref, times)
        for k in (0, 1, 1234, 2999):
            for i in range(3):
                np.testing.assert_array_equal(table[i][k], np.broadcast_to(ref.sample(times[k])[i], table[i][k].shape))
    dists = [paper_disturbance(), RandomDisturbance([0.3, 0.1], seed=4, hold=2e-3),
             SumDisturbance([paper_disturbance(), RandomDisturbance([0.3, 0.1], seed=5)]),
             stack_disturbances([RandomDisturbance([0.3, 0.1], seed=s) for s in range(3)]),
             stack_disturbances([paper_disturbance(), ConstantDisturbance([1.0, 2.0])]),
             CallableDisturbance(lambda t: np.array([t, -t]), 2)]
    for d in dists:
        table = disturbance_table(d, times)
        for k in (0, 1, 1023, 1024, 2047, 2999):
            np.testing.assert_array_equal(table[k], d.value(times[k]))
    # Sensor noise of period k depends on (seed, k) only: the same in any block and any batch.
    models = [SensorNoise(1e-3, 2e-3, seed=3), None, SensorNoise([1e-2, 0.0], [0.1, 0.1], seed=9)]
    bank = SensorBank(models, 2, 1e-3)
    nq, nv = bank.noise_table(0, 3000)
    for k in (0, 5, 1023, 1024, 2999):
        q1, v1 = bank.noise_table(k, k + 1)
        np.testing.assert_array_equal(nq[k], q1[0])
        np.testing.assert_array_equal(nv[k], v1[0])
    alone_q, _ = SensorBank(models[2:], 2, 1e-3).noise_table(0, 3000)
    np.testing.assert_array_equal(alone_q[:, 0], nq[:, 2])
    np.testing.assert_array_equal(nq[:, 1], 0.0)


@pytest.mark.slow
def test_fault_bank_matches_the_fault_definitions():
    """FaultBank's vectorised evaluation against u_f = stuck ? τ : (Π k)·u + Σ b from the
    Fault objects' own active() and gain() (module doc of dsmc_pin.faults)."""
    rng = np.random.default_rng(3)
    scenarios = []
    for _b in range(12):
        fs = []
        for _ in range(int(rng.integers(0, 4))):
            j, onset = int(rng.integers(0, 3)), float(rng.uniform(0, 2))
            end = onset + float(rng.uniform(0.1, 1.5)) if rng.random() < 0.3 else None
            fs.append([LossOfEffectiveness(j, onset, end=end, factor=float(rng.uniform())),
                       StuckActuator(j, onset, end=end, torque=float(rng.normal())),
                       BiasFault(j, onset, end=end, bias=float(rng.normal())),
                       IntermittentFault(j, onset, end=end, factor=float(rng.uniform()),
                                         period=float(rng.uniform(0.05, 0.5)), duty=float(rng.uniform(0.1, 1))),
                       DriftFault(j, onset, end=end, rate=float(rng.uniform(0.1, 1)),
                                  floor=float(rng.uniform(0, 0.5)))][int(rng.integers(0, 5))])
        scenarios.append(fs)
    bank = FaultBank(scenarios, 3, horizon=3.0)
    u = rng.normal(size=(12, 3))
    for t in np.arange(0, 3000) * 1e-3:
        expected = u.copy()
        for b, fs in enumerate(scenarios):
            for j in range(3):
                on = [f for f in fs if f.joint == j and f.active(t)]
                k = np.prod([f.gain(t) for f in on if not isinstance(f, (StuckActuator, BiasFault))])
                expected[b, j] = k * u[b, j] + sum(f.bias for f in on if isinstance(f, BiasFault))
                stuck = [f for f in on if isinstance(f, StuckActuator)]
                if stuck:
                    expected[b, j] = stuck[-1].torque
        np.testing.assert_allclose(bank.apply(t, u), expected, rtol=1e-15, atol=1e-15)
        assert bank.flags(t).tolist() == [f.active(t) for fs in scenarios for f in fs]


def test_metrics_block_update_equals_sample_by_sample():
    rng = np.random.default_rng(5)
    B, n, K = 5, 2, 400
    faults = [[LossOfEffectiveness(0, 0.1, factor=0.5)], [], [BiasFault(1, 0.2, bias=1.0)],
              [LossOfEffectiveness(1, 0.05, factor=0.5), LossOfEffectiveness(0, 0.3, factor=0.5)], []]
    t = np.arange(K) * 1e-3
    E = rng.normal(0, 0.02, (K, B, n))
    TAU = rng.normal(0, 5, (K, B, n))
    KH = rng.uniform(0.4, 1.0, (K, B, n))
    ACT = np.ones((K, B), dtype=bool)
    ACT[250:, 1] = False
    ACT[399:, 3] = False
    one = MetricsAccumulator(B, n, faults, 1e-3)
    blocks = MetricsAccumulator(B, n, faults, 1e-3)
    for k in range(K):
        one.update(t[k], E[k], TAU[k], ACT[k], KH[k])
    for s in (slice(0, 7), slice(7, 250), slice(250, 251), slice(251, K)):
        blocks.update_block(t[s], E[s], TAU[s], ACT[s], KH[s])
    for b in range(B):
        assert one.finish(b, 0.4) == blocks.finish(b, 0.4)
    # The definitions, for scenario 0 (always active): sqrt(mean e²), max |u|, Σ|Δu| / T.
    m = blocks.finish(0, 0.4)
    np.testing.assert_allclose(m["rms_error"], np.sqrt((E[:, 0] ** 2).mean(axis=0)), rtol=1e-12)
    np.testing.assert_array_equal(m["max_abs_torque"], np.abs(TAU[:, 0]).max(axis=0))
    np.testing.assert_allclose(m["torque_total_variation"], np.abs(np.diff(TAU[:, 0], axis=0)).sum(axis=0) / 0.4,
                               rtol=1e-12)
    np.testing.assert_array_equal(m["k_hat_final"], KH[-1, 0])
    assert blocks.finish(1, 0.25)["k_hat_final"] == KH[249, 1].tolist()
