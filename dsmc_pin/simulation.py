"""The fixed-step closed loop: one scenario (:func:`simulate`) or many in lockstep
(:func:`simulate_batch`)::

    reference -> sensors -> controller -> actuators (limits, lag) -> [diagnosis]
              -> faults -> transmission -> + u_d -> plant (-> friction)

Every stage works on scenario rows of (B, n) arrays (B = 1 for one scenario) and is
written once (:mod:`dsmc_pin.loop` has the period, :mod:`dsmc_pin.engine` assembles and
drives it, :mod:`dsmc_pin.cases` validates the inputs, :mod:`dsmc_pin.watch` decides a
divergence, :mod:`dsmc_pin.outcomes` builds what comes back):

* the reference, the disturbance, sensor noise and faults are pure functions of time,
  tabulated for a block of control periods before the block runs;
* the controller runs once per control period ``control_dt`` at t = k · control_dt from
  what the sensors output, and its command is held for the period;
* actuators: saturation and rate limit once per period, the lag once per plant step;
  then the faults act on what the actuator delivers, then the disturbance is added at
  the integrator's stage times;
* the plant is integrated with step ``dt`` (an integrator of
  :data:`~dsmc_pin.integrators.INTEGRATORS`), an integer number of steps per control
  period, its joint friction implicitly.

Time is always ``k · dt`` or ``k · control_dt``, never an accumulated sum.  A scenario
whose state turns non-finite or leaves the bounds (|q| <= q_max, |q̇| <= v_max), or whose
stage produces non-finite values, is retired at that period with an explicit reason; the
others carry on.  A controller that returns the wrong shape is a programming error and
raises :class:`~dsmc_pin.errors.DimensionError` naming it.  Nothing is drawn or slept
inside the loop: plot and replay the returned :class:`~dsmc_pin.results.SimulationResult`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence

from .cases import MAX_PLANT_STEPS, MAX_RECORD_BYTES, Case, CaseOutcome, SimOptions, prepare_cases
from .controllers.base import Controller
from .engine import Run
from .errors import ParameterError, SimulationDiverged
from .faults import Fault
from .results import SimulationResult
from .sensors import Sensors

__all__ = ["SimOptions", "Case", "CaseOutcome", "simulate", "simulate_batch", "prepare_cases",
           "MAX_PLANT_STEPS", "MAX_RECORD_BYTES"]

def simulate(plant, controller: Controller, reference, q0, v0=None, *, faults: Sequence[Fault] = (),
             disturbance=None, sensors: Sensors | None = None, actuators=None, diagnosis=None,
             accommodate: bool = True, raise_on_divergence: bool = False, meta: dict | None = None,
             progress: Callable[[int, int], None] | None = None, sensor_noise: Sensors | None = None,
             **options) -> SimulationResult:
    """Simulate one scenario and return its recorded result.

    ``plant`` is the :class:`~dsmc_pin.arm.Arm` that is integrated; ``controller`` may
    hold a different arm (model mismatch).  ``options`` are the run's
    :class:`SimOptions` (``duration`` = 10 s, ``dt`` = 1 ms, ``control_dt``,
    ``integrator`` = "rk4", ``record_every`` = 1, ``q_max``, ``v_max``, ``metrics``).  A
    diverging run returns a result with ``diverged=True`` and the time and reason in
    ``meta`` (samples up to the last finite state), or raises :class:`SimulationDiverged`
    if ``raise_on_divergence``.  ``progress(k, N)`` is called after each block of control
    periods (at most every 2000) and at the end.
    """
    valid = {f.name for f in dataclasses.fields(SimOptions)}
    unknown = sorted(set(options) - valid)
    if unknown:
        raise ParameterError(f"simulate() got unknown option(s) {unknown}; valid: {sorted(valid)} "
                             "(and faults, disturbance, sensors, actuators, diagnosis, accommodate, "
                             "raise_on_divergence, meta, progress)")
    opts = SimOptions(**{"duration": 10.0, **options})
    case = Case(controller, reference, q0, v0, faults, disturbance, sensor_noise, True, dict(meta or {}),
                sensors=sensors, actuators=actuators, diagnosis=diagnosis, accommodate=accommodate)
    out = simulate_batch(plant, [case], opts, progress=progress)[0]
    if out.diverged and raise_on_divergence:
        assert out.diverged_time is not None and out.diverged_reason is not None   # set when diverged
        raise SimulationDiverged(out.diverged_time, out.diverged_reason)
    assert out.result is not None
    return out.result


def _caused_by_interrupt(exc: BaseException) -> bool:
    seen = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def _interrupt_is_interrupt(fn):
    """A Ctrl-C that lands while a compiled kernel boxes its result reaches Python as
    numba's SystemError ("returned a result with an exception set") with the
    KeyboardInterrupt as its cause: re-raise it as the KeyboardInterrupt it is (the CLI
    and the campaigns treat an interrupt as one)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SystemError as e:
            if _caused_by_interrupt(e):
                raise KeyboardInterrupt from e
            raise
    return wrapper


@_interrupt_is_interrupt
def simulate_batch(plant, cases: Sequence[Case], opts: SimOptions, threads: int | None = None,
                   progress: Callable[[int, int], None] | None = None) -> list[CaseOutcome]:
    """Simulate B scenarios of one plant arm in lockstep (see the module doc).

    All cases share the controller type and controller arm; gains, references, faults,
    disturbances, sensors, actuators and initial states may differ.  The batch runs on
    ``threads`` threads (all cores by default, or ``DSMC_PIN_THREADS``), each scenario
    on one of them.  Scenarios with ``record=False`` keep only their metrics.
    """
    run = Run(plant, prepare_cases(plant, list(cases), opts), opts, threads)
    run.drive(progress)
    return run.outcomes()
