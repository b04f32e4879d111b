"""The transmission stage: faults with a memory, between the faults' effect and the joint.

The actuator faults of :mod:`dsmc_pin.faults` whose role is ``"gain"``, ``"bias"`` or
``"override"`` are pure functions of time applied to the torque.  A fault of role
``"transmission"`` (:class:`~dsmc_pin.faults.Backlash`) has a state of its own that
evolves with the torque it carries.  Its class gives

* ``kernel(b, c, jj, X, u, P)``: the torque u (n,) of scenario b at plant step jj (row of
  the block's activity table) mapped in place to what the joint receives, its state
  (in X) updated (P: the plant stage's arguments, for the step dt);
* ``transmission_args(faults, first)``: X for the batch's faults of that kind, at rest.

This stage collects a run's transmission faults, gives the loop the kernel to bind as
its ``TRANSMIT`` stage and, per block, X with the faults' activity tabulated.  A new
transmission fault is its class and kernel in :mod:`dsmc_pin.faults` and the description
of its fields in the config's fault table; nothing here or in the loop changes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import ParameterError
from .faults import Fault

__all__ = ["TransmissionStage"]


class TransmissionStage:
    """The transmission faults of a batch (``faults[b]``: scenario b's resolved faults):
    :attr:`kernel`, the loop's ``TRANSMIT`` (None: no transmission fault in the run), and
    :meth:`args` per block."""

    def __init__(self, faults: Sequence[Sequence[Fault]]):
        flat = [(b, f) for b, fs in enumerate(faults) for f in fs if f.role == "transmission"]
        kinds = sorted({type(f).kind for _, f in flat})
        if len(kinds) > 1:
            raise ParameterError(f"a run may have one kind of transmission fault, got {kinds}")
        self.flat = [f for _, f in flat]
        self.kernel = type(self.flat[0]).kernel if flat else None
        first = np.zeros(len(faults) + 1, dtype=np.int64)
        for b, _ in flat:
            first[b + 1:] += 1
        self._args: Any = type(self.flat[0]).transmission_args(self.flat, first) if flat else ()

    def args(self, times):
        """The kernel arguments for the plant steps at ``times`` (K·m,): the faults' state
        and their activity at each step; () without transmission faults."""
        if not self.flat:
            return ()
        t = np.asarray(times, dtype=float).reshape(-1, 1)
        active = np.zeros((t.shape[0], len(self.flat)), dtype=np.bool_)
        for i, f in enumerate(self.flat):
            active[:, i] = type(f).rule_active(t, type(f).parameters([f]))[:, 0]
        return self._args._replace(active=active)
