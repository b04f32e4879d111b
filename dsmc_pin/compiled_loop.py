"""The closed loop of one scenario with the DSMC, as one compiled kernel per block.

:func:`~dsmc_pin.simulation.simulate_batch` runs the loop's stages from Python, one
kernel call (or Pinocchio call) per stage and period: about 12 µs of calls per period
for a two-joint arm whose arithmetic takes 2 µs.  When the run is one scenario of a
frictionless fixed-base arm, the native bridge is on (:mod:`dsmc_pin.native`), the
controller is the DSMC (:class:`~dsmc_pin.controllers.dsmc.AdaptiveDSMC`, not
accommodated) and no diagnosis or locked joint is in play, the simulator hands whole
blocks of periods to :func:`run_periods` instead: the same stage kernels, called in the
same order on the same arrays, from one compiled loop.  Nothing here is a rule of its
own: every number comes from the stages' kernels (sensors, the DSMC period, actuators,
faults and the plant step, recording, metrics, the divergence test), so a run gives the
same numbers, bit for bit, as the Python loop (tests/test_native.py).

A block ends at the end of the tabulated block of periods, at the next progress
report, or at the first period whose state or stage output is bad; the simulator then
takes over with the state the kernel returns (and, after a bad period, retires the
scenario exactly as its own loop does).
"""

from __future__ import annotations

import numpy as np

from .actuators import actuator_command, actuator_deliver
from .controllers.dsmc import _KHAT, AdaptiveDSMC, _period_native
from .jit import kernel
from .metrics import _store as _metrics_store
from .recording import _store_rows, _store_slots
from .sensors import sensor_measure
from .simulation import _plant_step_native, _state_codes

__all__ = ["run_periods", "accepts", "compiled_arrays"]


@kernel
def run_periods(k0, k1, kb, Tc, dt, m, stepper, model, data, q_max, v_max,           # noqa: C901
                ref_q, ref_v, ref_a, noise_q, noise_v, noisy, gain, bias, stuck, stuck_torque, d0, d1, d2, n_dist,
                dist_k, fault_flags, k_true,
                sensing, joint, diff, alpha, latency, line, s_k,
                observe, adapt, X, H, G, S, W, N, P,
                commanding, limit, max_step, lagging, lag, beta, a_usat, a_y,
                Q, V, U, ws, A,
                rec_every, signals, rec_rows, slot_block, slots, rec_flags, has_flags,
                buffered, has_k_true, buf_t, E, TAU, TAU_A, K_HAT, K_TRUE,
                codes, last):
    """Periods [k0, k1) of one scenario (see the module doc); ``kb``: the first period of
    the tables' block (row k − kb).  Returns (the next period, whether period next − 1
    was bad, the sensors' delay line and count, the DSMC's X and H, the actuators' held
    command and lag output, Q, V).  ``last`` (5, 1, n) gets that period's measured q,
    q̇, command, saturated command, applied torque and, for a bad period, is what the
    simulator's divergence test reads again."""
    B, n = Q.shape
    silent = np.zeros((B, n))
    u_f = np.empty((B, n))
    bad = False
    k = k0
    while k < k1:
        kk = k - kb
        t = k * Tc
        q, v = Q, V
        # sensors
        if sensing:
            seen, line = sensor_measure(q, v, noise_q[kk] if noisy else silent, noise_v[kk] if noisy else silent,
                                        joint, diff, alpha, latency, Tc, line, s_k)
            s_k += 1
            qm, vm = seen[0], seen[1]
        else:
            qm, vm = q, v
        # controller
        Xn, Hn = np.empty_like(X), np.empty_like(H)
        tau = np.empty((B, n))
        _period_native(True, observe, adapt, X, H, qm, vm, ref_q[kk], ref_v[kk], ref_a[kk], G, S, Xn, Hn, W, N, P,
                       tau)
        X, H = Xn, Hn
        # actuators, faults, disturbance, plant
        if commanding:
            u_sat = actuator_command(tau, a_usat, limit, max_step)
        else:
            u_sat = tau
        a_usat = u_sat
        u_applied = u_f
        for j in range(m):
            if lagging:
                u_act, a_y = actuator_deliver(u_sat, a_y, beta, lag)
            else:
                u_act = u_sat
            u_f = np.empty((B, n))
            Qn, Vn = np.empty_like(Q), np.empty_like(V)
            _plant_step_native(kk * m + j, u_act, gain, bias, stuck, stuck_torque, d0, d1, d2, n_dist, u_f, U,
                               stepper, model, data, Q, V, ws, dt, A, Qn, Vn)
            Q, V = Qn, Vn
            if j == 0:
                u_applied = u_f
        # record, measure, watch
        if buffered:
            buf_t[kk] = t
            _metrics_store(kk, q, ref_q[kk], tau, u_applied, X[_KHAT], k_true[kk * m] if has_k_true else tau,
                           True, has_k_true, has_k_true, E, TAU, TAU_A, K_HAT, K_TRUE)
        if rec_every > 0 and k % rec_every == 0:
            i = k // rec_every
            _store_rows(signals, i, rec_rows, q, v, qm, vm, ref_q[kk], ref_v[kk], tau, u_sat, u_applied, dist_k[kk])
            if has_flags:
                for f in range(rec_flags.shape[1]):
                    rec_flags[i, f] = fault_flags[kk * m, f]
            _store_slots(slot_block, i, rec_rows, X, slots)
        for i in range(n):
            last[0, 0, i], last[1, 0, i], last[2, 0, i] = qm[0, i], vm[0, i], tau[0, i]
            last[3, 0, i], last[4, 0, i] = u_sat[0, i], u_applied[0, i]
        k += 1
        if _state_codes(Q, V, n, qm, vm, tau, u_applied, q_max, v_max, codes):
            bad = True
            break
    return k, bad, line, s_k, X, H, a_usat, a_y, Q, V


def accepts(controller) -> bool:
    """Whether this controller's periods can run here: the DSMC's own step (a subclass
    that overrides ``step`` cannot)."""
    return isinstance(controller, AdaptiveDSMC) and type(controller).step is AdaptiveDSMC.step


def compiled_arrays(controller, c_state):
    """The DSMC's arrays :func:`run_periods` works on, or None when this state cannot go
    through it (not started, accommodated, or without the bridge)."""
    if not accepts(controller) or not c_state.started or c_state.accommodated or c_state.c.native is None:
        return None
    c = c_state.c
    return c.observe, bool(controller.params.adapt), c.G, c.S, c.W, c.N, c.native
