"""What a run returns per scenario: its metrics, divergence, diagnosis decisions,
outcome and recorded result, built once the loop has finished."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import native
from .cases import Case, CaseOutcome, SimOptions
from .faults import FaultBank
from .metrics import MetricsAccumulator
from .recording import Recorder
from .verdict import left_passive

__all__ = ["outcomes", "diagnosis_metrics", "decide_outcome", "K_HELD"]

#: What a controller's ``k_held`` diagnostic says of its gain estimate k̂ at the end of the
#: run (``k_hat_held`` per joint): the law used the estimate, or held it because the
#: command was too steady to tell k u from b, or because the estimate was too uncertain
#: (noise, resolution, a k/b confusion).  A k̂ that did not settle on a fault is explained
#: by the last two (issue 22 item 13).
K_HELD = {0: "estimated", 1: "held: low excitation", 2: "held: not confident"}


def outcomes(plant, cases: Sequence[Case], opts: SimOptions, metrics: MetricsAccumulator, rec: Recorder,
             bank: FaultBank, div_time: np.ndarray, div_reason: list[str | None], wall: float,
             code_log: list | None, diagnosis_note: str | None, accommodated: Sequence[bool],
             estimate_keys: Sequence[str], k_held: np.ndarray | None = None,
             acted: np.ndarray | None = None) -> list[CaseOutcome]:
    """Per scenario: metrics (with the diagnosis's when ``code_log`` is given, or the note
    of why it did not run), divergence, outcome, and the recorded result of recorded ones.
    ``k_held`` (B, n): the controller's last ``k_held`` diagnostic, if it reports one
    (written as ``k_hat_held``, :data:`K_HELD`).  ``acted`` (B, n): the codes the
    accommodation acted on at the end (the controller's; ``passive_joints``)."""
    B, n = len(cases), plant.n
    Tc, dt, N = opts.control_dt, opts.dt, opts.periods
    assert Tc is not None                                   # set by SimOptions.__post_init__
    out = []
    for b, c in enumerate(cases):
        diverged = not np.isnan(div_time[b])
        run_time = float(div_time[b]) if diverged else N * Tc
        mt = metrics.finish(b, run_time, plant.joint_names)
        if k_held is not None:
            mt["k_hat_held"] = [K_HELD.get(int(round(float(x))), "unknown") for x in k_held[b]]
        mt.update(diverged=diverged, diverged_time=None if not diverged else float(div_time[b]),
                  diverged_reason=div_reason[b], wall_time_s=wall / B, steps=int(round(run_time / dt)))
        if code_log is not None:
            diagnosis_metrics(mt, code_log[b], c.faults, run_time, n, plant.joint_names,
                              None if acted is None or not accommodated[b] else acted[b])
        elif diagnosis_note is not None:
            mt["diagnosis"] = diagnosis_note
        mt.update(decide_outcome(mt, plant.joint_names, code_log is not None and accommodated[b],
                                 opts.metrics.threshold))
        result = None
        if c.record:
            meta = _meta(plant, c, opts, mt, run_time, wall / B)
            result = rec.result(b, bank, meta, Tc, plant.joint_names, estimate_keys)
        out.append(CaseOutcome(mt, diverged, mt["diverged_time"], div_reason[b], result))
    return out


def diagnosis_metrics(mt: dict, log, faults, run_time: float, n: int, joint_names, acted=None) -> None:
    """Per fault ``detected_at``, ``isolated_joint`` (+ ``_name``), ``classified_as``,
    ``detection_delay``; per run ``false_alarms``, ``diagnosis_events``, the
    ``lost_joints`` (classified free swing, stuck or locked at the end) and the
    ``passive_joints``: those the accommodation made passive or locked at the end (``acted``,
    the codes the controller was given; none without an accommodation).  A class the
    diagnosis has not confirmed is not acted on (:meth:`~dsmc_pin.diagnosis.Diagnoser.actionable`),
    so ``passive_joints`` is the subset of ``lost_joints`` the controller abandoned."""
    from .diagnosis import CODES, LOST, attribute, events

    times = [0.0] + [t for t, _ in log] + [run_time]
    rows = [np.zeros(n, dtype=np.int64)] + [c for _, c in log] + [log[-1][1] if log else np.zeros(n, np.int64)]
    evs = events(np.array(times), np.stack(rows), joint_names)
    att = attribute(evs, faults, joint_names)
    for f, a in zip(mt["faults"], att["faults"], strict=True):   # both: one per fault of the run
        f.update(detected_at=a["detected_at"], isolated_joint=a["isolated_joint"],
                 isolated_joint_name=a["isolated_joint_name"], classified_as=a["classified_as"],
                 classified_at=a["classified_at"], detection_delay=a["delay"])
    mt["false_alarms"] = att["false_alarms"]
    mt["false_alarm_times"] = att["false_alarm_times"]
    mt["diagnosis_events"] = evs
    final = rows[-1]
    mt["lost_joints"] = [str(joint_names[j]) for j in range(n)
                         if CODES[int(final[j])] in ("free_swing", "stuck", "locked")]
    mt["passive_joints"] = [] if acted is None else [str(joint_names[j]) for j in range(n) if int(acted[j]) in LOST]


def decide_outcome(mt: dict, joint_names, accommodated: bool, threshold: float) -> dict:
    """The run's ``outcome``, the one place it is decided: ``"diverged"``; ``"degraded"``
    (joints diagnosed lost and the controller reconfigured on them) with
    ``degraded_bounded`` (every joint still controlled within the metrics threshold over
    the run's last second); ``"lost"`` (diagnosed, nothing reconfigured: accommodation
    off or a controller without it); else ``"ok"``."""
    if mt.get("diverged"):
        return {"outcome": "diverged"}
    lost = mt.get("lost_joints") or []
    if not lost:
        return {"outcome": "ok"}
    lost = left_passive(mt) if accommodated else []           # the joints reconfigured on
    if not lost:
        return {"outcome": "lost", "degraded_bounded": False}
    fin = mt.get("final_max_error")
    keep = [j for j, name in enumerate(joint_names) if str(name) not in lost]
    return {"outcome": "degraded",
            "degraded_bounded": bool(fin is not None and keep and all(fin[j] <= threshold for j in keep))}


def _meta(plant, case: Case, opts: SimOptions, metrics: dict, run_time: float, wall: float) -> dict:
    ctrl = case.controller
    assert case.v0 is not None                              # set by prepare_cases
    return {
        **case.meta,
        "arm": plant.source.to_dict(),
        "arm_name": plant.name,
        "joint_names": list(plant.joint_names),
        "controller": ctrl.describe(),
        "controller_arm": ctrl.arm.source.to_dict(),
        "reference": case.reference.to_dict() if hasattr(case.reference, "to_dict") else repr(case.reference),
        "disturbance": case.disturbance.to_dict() if hasattr(case.disturbance, "to_dict") else repr(case.disturbance),
        "sensors": None if case.sensors is None else case.sensors.to_dict(),
        "actuators": None if case.actuators is None else case.actuators.to_dict(),
        "faults": [f.to_dict() for f in case.faults],
        "q0": np.asarray(case.q0).tolist(), "v0": np.asarray(case.v0).tolist(),
        "duration": opts.duration, "duration_run": run_time, "dt": opts.dt, "control_dt": opts.control_dt,
        "integrator": opts.integrator, "record_every": opts.record_every,
        "metrics_threshold": opts.metrics.threshold,
        "diverged": metrics["diverged"], "diverged_time": metrics["diverged_time"],
        "diverged_reason": metrics["diverged_reason"], "wall_time_s": wall,
        "native_bridge": native.STATUS,          # what wall_time_s depends on (dsmc_pin.native)
        "metrics": metrics,
    }
