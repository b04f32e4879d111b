"""Whether a run succeeded: one strict rule, the same for every controller.

A run **succeeds** when all three hold:

1. it did not diverge;
2. it abandoned no healthy joint: every joint the accommodation left passive or locked
   at the end (metrics ``passive_joints``, present only when the diagnosis ran; a class
   the diagnosis did not confirm, or an accommodation that is off, leaves none; results
   without that key: ``lost_joints``, the joints classified lost) is a joint
   that the rule below excludes; any other is a *healthy joint abandoned*, a failure;
3. over the run's final window (metrics ``final_max_error``: the last
   ``MetricsConfig.final_window`` = 1 s, starting at metrics ``final_from``) every
   *judged* joint has max |e| <= ``threshold`` (``MetricsConfig.threshold`` = 0.01 rad,
   m for a prismatic joint).

The judged joints are all joints but the **excluded** ones: a joint is excluded only
if one of the scenario's own faults (ground truth, never the diagnosis) makes it
uncontrollable by physics for the whole final window, that is a fault whose onset is
at or before the window's start and whose ``end`` is not before the run's end, and
which is one of

* a loss with ``factor = 0`` (the free swing),
* a drift that has reached ``floor = 0`` by the window's start
  (onset + 1/rate <= window start: a free swing too),
* an intermittent loss with ``factor = 0`` and ``duty = 1`` (acting all the time),
* a stuck actuator,
* a locked joint.

The exclusion depends on the scenario alone, so it is the same for every controller:
a baseline is not judged on a free-swinging joint any more than the accommodating
controller that stopped commanding it.  With no joint left to judge (every joint
excluded) the run is not a success: there is nothing it controlled.

Beside ``success`` the verdict reports ``diverged``, the names of the healthy joints
abandoned, the worst final error over the judged joints (rad or m; None when the run
ended before the window), the torque total variation Σ_j TV_j (N·m/s, the sum over
joints of metrics ``torque_total_variation``), the excluded joints, and a one-line
``reason`` for a failure.

:func:`judge` is a pure function of a run's metrics dict and its resolved faults (joint
indices, :meth:`dsmc_pin.faults.Fault.resolve`); :func:`judge_scenario` resolves them
from a :class:`~dsmc_pin.scenarios.Scenario`.  Campaigns, their summaries, the headline
script and the tuner all decide success here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

from .metrics import MetricsConfig

__all__ = ["Verdict", "judge", "judge_scenario", "judge_row", "excluded_joints", "left_passive", "VERDICT_COLUMNS",
           "VERDICT_DTYPES"]

_DEFAULT = MetricsConfig()
#: The verdict's columns in a campaign table (``success`` first).
VERDICT_COLUMNS = ("success", "verdict", "diverged", "healthy_abandoned", "healthy_abandoned_joints",
                   "worst_final_error", "torque_tv", "excluded_joints")


#: Their pandas dtypes.
VERDICT_DTYPES = {"success": "boolean", "verdict": object, "diverged": "boolean", "healthy_abandoned": "Int64",
                  "healthy_abandoned_joints": object, "worst_final_error": "float64", "torque_tv": "float64",
                  "excluded_joints": object}


class Verdict(NamedTuple):
    """The strict rule's answer for one run (see the module doc)."""

    success: bool
    diverged: bool
    healthy_abandoned: tuple[str, ...]     # joint names
    worst_final_error: float | None        # max over judged joints of the final window's max |e|, rad or m
    torque_tv: float | None                # Σ over joints of torque_total_variation, N·m/s
    excluded: tuple[str, ...]              # joint names excluded by the scenario's faults
    reason: str                            # "" on success, else why not

    def columns(self) -> dict[str, Any]:
        """The verdict as campaign-table cells (:data:`VERDICT_COLUMNS`)."""
        return {"success": self.success, "verdict": self.reason or "success", "diverged": self.diverged,
                "healthy_abandoned": len(self.healthy_abandoned),
                "healthy_abandoned_joints": ", ".join(self.healthy_abandoned),
                "worst_final_error": self.worst_final_error, "torque_tv": self.torque_tv,
                "excluded_joints": ", ".join(self.excluded)}


def _uncontrollable(fault: Any, window_start: float, run_end: float) -> bool:
    """Whether ``fault`` leaves its joint uncontrollable over all of [window_start, run_end)."""
    if float(fault.onset) > window_start + 1e-12:
        return False
    if fault.end is not None and float(fault.end) < run_end - 1e-12:
        return False
    kind = fault.kind
    if kind in ("stuck", "locked"):
        return True
    if kind == "loss":
        return float(fault.factor) == 0.0
    if kind == "drift":
        return float(fault.floor) == 0.0 and float(fault.onset) + 1.0 / float(fault.rate) <= window_start + 1e-12
    if kind == "intermittent":
        return float(fault.factor) == 0.0 and float(fault.duty) >= 1.0
    return False


def excluded_joints(faults: Sequence[Any], window_start: float, run_end: float) -> set[int]:
    """Indices of the joints the rule excludes (see the module doc); ``faults`` resolved."""
    return {int(f.joint) for f in faults if _uncontrollable(f, window_start, run_end)}


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def left_passive(metrics: Mapping[str, Any]) -> list[str]:
    """The joints a run's accommodation left passive or locked at the end (metrics
    ``passive_joints``; results without it: ``lost_joints``, the joints classified lost)."""
    names = metrics["passive_joints"] if "passive_joints" in metrics else metrics.get("lost_joints")
    return [str(j) for j in names or []]


def judge(metrics: Mapping[str, Any], faults: Sequence[Any], joint_names: Sequence[str], *, duration: float,
          threshold: float = _DEFAULT.threshold, final_window: float = _DEFAULT.final_window) -> Verdict:
    """The strict verdict of one run (see the module doc).

    ``metrics``: the run's metrics dict (:meth:`dsmc_pin.metrics.MetricsAccumulator.finish`
    plus the simulator's ``diverged`` and, when the diagnosis ran, ``lost_joints``).
    ``faults``: the scenario's faults with joint indices (:meth:`~dsmc_pin.faults.Fault.resolve`).
    ``joint_names``: the arm's joints, in order.  ``duration``: the planned run time, s.
    ``threshold``: the error bound, rad (m for a prismatic joint).  ``final_window``: s,
    used for the window's start when the metrics do not give ``final_from``.
    """
    names = [str(j) for j in joint_names]
    diverged = bool(metrics.get("diverged"))
    start = metrics.get("final_from")
    window_start = float(start) if start is not None else max(0.0, float(duration) - float(final_window))
    excluded = excluded_joints(faults, window_start, float(duration))
    lost = left_passive(metrics)
    abandoned = tuple(j for j in lost if j not in {names[i] for i in excluded})
    tv = metrics.get("torque_total_variation")
    tv_values = [_finite(x) for x in tv] if isinstance(tv, list) else []
    torque_tv = sum(v for v in tv_values if v is not None) if tv_values and None not in tv_values else None
    final = metrics.get("final_max_error")
    judged = [i for i in range(len(names)) if i not in excluded]
    errors: dict[int, float] = {}
    if isinstance(final, list) and len(final) == len(names):
        errors = {i: v for i in judged if (v := _finite(final[i])) is not None}
    worst = max(errors.values()) if judged and len(errors) == len(judged) else None
    reason = ""
    if diverged:
        reason = "diverged"
    elif abandoned:
        reason = f"abandoned healthy joint(s) {', '.join(abandoned)}"
    elif not judged:
        reason = "no joint left to judge (every joint excluded by its fault)"
    elif worst is None:
        reason = "no final-window error (the run ended before its final window)"
    elif worst > threshold:
        over = [names[i] for i in judged if errors[i] > threshold]
        reason = f"final error {worst:.3g} > {threshold:g} on {', '.join(over)}"
    return Verdict(not reason, diverged, abandoned, worst, torque_tv,
                   tuple(names[i] for i in sorted(excluded)), reason)


def judge_scenario(scenario: Any, metrics: Mapping[str, Any] | None) -> Verdict:
    """:func:`judge` for a :class:`~dsmc_pin.scenarios.Scenario` and its run's metrics
    (None: the scenario raised before it ran, a failure), with the scenario's own
    threshold and final window (``[metrics]``)."""
    from .faults import fault_from_dict

    names = list(scenario.plant().joint_names)
    cfg = scenario.config
    if metrics is None:
        return Verdict(False, False, (), None, None, (), "error (the scenario raised)")
    faults = [fault_from_dict(f).resolve(names) for f in scenario.spec.get("faults", [])]
    return judge(metrics, faults, names, duration=float(cfg.duration), threshold=float(cfg.metrics.threshold),
                 final_window=float(getattr(cfg.metrics, "final_window", _DEFAULT.final_window)))


def judge_row(row: Mapping[str, Any], scenario: Any) -> Verdict:
    """:func:`judge_scenario` for a campaign result row (``outcome`` ok / diverged /
    error, ``metrics``): a scenario that raised (``error``) is a failure."""
    if row.get("outcome") == "error" or not row.get("metrics"):
        return judge_scenario(scenario, None)
    metrics = row["metrics"]
    if row.get("outcome") == "diverged" and not metrics.get("diverged"):
        metrics = {**metrics, "diverged": True}
    return judge_scenario(scenario, metrics)
