"""Joint friction F(q̇) of the paper's eq. (1).

Pinocchio's ABA and RNEA ignore ``model.damping`` and ``model.friction``, so the arm
adds this torque explicitly: the plant is ``M q̈ + C q̇ + G + F(q̇) = τ``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import DimensionError, ParameterError


@dataclass(frozen=True)
class JointFriction:
    """Viscous plus smoothed Coulomb friction, per joint.

    ``F(q̇) = viscous * q̇ + coulomb * tanh(q̇ / coulomb_velocity)``

    Parameters
    ----------
    viscous : one number, or an array (n,), N·m·s/rad (or N·s/m for prismatic joints), >= 0
    coulomb : one number, or an array (n,), N·m (or N), >= 0
    coulomb_velocity : float, rad/s (or m/s), > 0
        Velocity scale of the tanh that smooths sign(q̇); the friction torque
        reaches 76 % of ``coulomb`` at this speed.  A smooth model keeps the plant
        an ODE that fixed-step integrators converge on at their order.

    One number (a scalar, or an array of one entry as the scenario tables give it) is
    the coefficient of every joint: an arm sizes the friction it is given to its joints
    with :meth:`for_joints`, so ``JointFriction(0.2, 0.0)`` fits any arm.
    """

    viscous: np.ndarray
    coulomb: np.ndarray
    coulomb_velocity: float = 1e-2
    _zero: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        visc = np.atleast_1d(np.asarray(self.viscous, dtype=float))
        coul = np.atleast_1d(np.asarray(self.coulomb, dtype=float))
        for name, arr in (("viscous", visc), ("coulomb", coul)):
            if arr.ndim != 1:
                raise DimensionError(f"friction {name} must be one number or a 1-D array, got shape {arr.shape}")
            if not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise ParameterError(f"friction {name} coefficients must be finite and >= 0, got {arr.tolist()}")
        # One number for one coefficient and one per joint for the other: the number is
        # every joint's.
        if visc.shape == (1,) and coul.shape[0] > 1:
            visc = np.full(coul.shape, visc[0])
        elif coul.shape == (1,) and visc.shape[0] > 1:
            coul = np.full(visc.shape, coul[0])
        if visc.shape != coul.shape:
            raise DimensionError(
                f"friction viscous {visc.shape} and coulomb {coul.shape} must have the same length"
            )
        if not (np.isfinite(self.coulomb_velocity) and self.coulomb_velocity > 0):
            raise ParameterError(f"coulomb_velocity must be finite and > 0, got {self.coulomb_velocity!r}")
        object.__setattr__(self, "viscous", visc)
        object.__setattr__(self, "coulomb", coul)
        object.__setattr__(self, "_zero", bool(np.all(visc == 0) and np.all(coul == 0)))

    @classmethod
    def none(cls, n: int) -> JointFriction:
        """No friction on any of ``n`` joints (the paper's experiment)."""
        return cls(np.zeros(n), np.zeros(n))

    @property
    def n(self) -> int:
        """Entries per coefficient: the joint count, or 1 for one number per coefficient."""
        return self.viscous.shape[0]

    def for_joints(self, n: int) -> JointFriction:
        """This friction on an ``n``-joint arm: ``self`` when it has ``n`` entries; one
        number (either coefficient, or both) repeated on every joint; otherwise a
        :class:`~dsmc_pin.errors.DimensionError` that names both lengths."""
        if self.n == n:
            return self
        if self.n != 1:
            raise DimensionError(f"friction has {self.n} joints, the arm has {n}: give one number "
                                 f"(every joint) or {n} (one per joint) for viscous and coulomb")
        return JointFriction(np.full(n, self.viscous[0]), np.full(n, self.coulomb[0]), self.coulomb_velocity)

    @property
    def is_zero(self) -> bool:
        return self._zero

    def torque(self, v: np.ndarray) -> np.ndarray:
        """F(q̇) for ``v`` of shape (n,) or (B, n)."""
        if self._zero:
            return np.zeros_like(v)
        return self.viscous * v + self.coulomb * np.tanh(v / self.coulomb_velocity)

    def dtorque_dv(self, v: np.ndarray) -> np.ndarray:
        """Diagonal of ∂F/∂q̇ for ``v`` of shape (n,)."""
        if self._zero:
            return np.zeros_like(v)
        c = np.cosh(v / self.coulomb_velocity)
        return self.viscous + self.coulomb / (self.coulomb_velocity * c * c)
