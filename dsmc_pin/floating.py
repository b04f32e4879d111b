"""An arm on a free-floating base: the space manipulator, with Pinocchio's free-flyer root joint.

The full system has a 6-dof unactuated base (subscript b) and the n actuated arm joints
(subscript m).  Its configuration lives on SE(3) × Rⁿ: ``Qf = (p, quat, q_m)`` with the
base position p (m, world frame) and the base orientation as a unit quaternion
``(qx, qy, qz, qw)`` (Pinocchio's order), so ``nq = 7 + n``; its velocity
``Vf = (v_b, q̇_m)`` has ``nv = 6 + n`` entries, where ``v_b = (v, ω)`` is the base's
spatial velocity *in the base frame* (m/s, rad/s; Pinocchio's free-flyer convention).
The equations of motion, with every joint torque internal (no wrench on the base):

    [H_bb  H_bm] [v̇_b]   [h_b]   [ 0 ]
    [H_mb  H_mm] [q̈_m] + [h_m] = [τ_m],       h = C(Qf, Vf) Vf + G(Qf),        (1)

(H by CRBA, h by RNEA).  The base rows of H Vf are the total spatial momentum of the
system expressed in the base frame, so a system at rest, or one whose momentum is zero,
keeps it zero, and its base velocity follows from the joints:

    v_b = −H_bb⁻¹ H_bm q̇_m.                                                       (2)

Eliminating v̇_b = −H_bb⁻¹ (H_bm q̈_m + h_b) from the base rows of (1) gives the
*reduced* (generalized-inertia) joint dynamics that the controllers act on:

    H* q̈_m + h* = τ_m,    H* = H_mm − H_mb H_bb⁻¹ H_bm,    h* = h_m − H_mb H_bb⁻¹ h_b,   (3)

with h evaluated at the velocity (2).  :class:`FloatingBaseArm` presents these through
the same methods as a fixed :class:`~dsmc_pin.arm.Arm` (``mass_matrix`` is H*,
``rnea_batch`` is (3) solved for τ_m, ``aba_batch`` is the full ABA with zero base
wrench, ``minv_batch`` is (H⁻¹)_mm = H*⁻¹), so every controller runs on it unchanged.

Why these are functions of (q_m, q̇_m) only (they are evaluated at the neutral base pose):
in Pinocchio's local free-flyer coordinates H and C do not depend on the base pose at
all, and a *uniform* gravity field drops out of (3) exactly: Pinocchio applies gravity as
a base acceleration −g, so G = H_{·b} a_g and h*'s gravity part is
H_mb a_g − H_mb H_bb⁻¹ H_bb a_g = 0 (the equivalence principle: a freely falling
spacecraft's joints do not feel gravity; only its COM falls).  Gravity is zero by
default for a floating base anyway.  What (2)–(3) do assume is zero total momentum
(more precisely: zero angular momentum about the COM; a uniform linear momentum does
not change the joint motion).  The plant methods (``forward_dynamics_full``) integrate
the full system (1) for any state; a state with non-zero angular momentum makes the
reduced model a mismatched model for a controller, nothing worse.

References: Y. Umetani and K. Yoshida, "Resolved motion rate control of space
manipulators with generalized Jacobian matrix", IEEE Trans. Robotics and Automation 5(3),
1989 (the zero-momentum reduction); R. Featherstone, *Rigid Body Dynamics Algorithms*,
Springer 2008, §9.5 (floating-base inverse dynamics); SpaceDyn and SPART, which compute
the same generalized inertia.  See docs/floating_base.md for the numbers.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .arm import Arm
from .arm_loading import check_rotational_inertia, check_scalar_joints, root_link_name, set_base_inertia
from .errors import DimensionError, ModelError, ParameterError
from .friction import JointFriction

#: ABA in the WORLD convention, the one Pinocchio's abaInParallel uses: single states and
#: batches then give bit-identical accelerations (the default LOCAL differs by ~1e-14).
_WORLD = pin.Convention.WORLD

__all__ = ["QUATERNION_TOL", "SPACE_PAPER_BASE_MASS", "FloatingBaseArm", "set_base_inertia", "space_paper"]

#: A quaternion whose norm differs from 1 by more than this is refused (a typed
#: ``0.7071`` is 5e-6 off: write more digits); closer ones are normalised exactly.
QUATERNION_TOL = 1e-9

#: The ``space-paper`` arm's base: a 50 kg uniform cube of side 1 m (issue 13).
SPACE_PAPER_BASE_MASS = 50.0


def space_paper(base_mass: float = SPACE_PAPER_BASE_MASS, side: float = 1.0, *,
                friction: JointFriction | None = None, gravity=None) -> FloatingBaseArm:
    """The paper's two-link arm on a free-floating uniform cube (the ``space-paper`` arm).

    ``base_mass`` in kg (50 by default), ``side`` in m (1 by default); a uniform cube has
    I = m side² / 6 about each axis through its centre, which is put at the base link's
    origin (the first joint's axis passes through it).  Zero gravity unless given.
    """
    m = float(base_mass)
    s = float(side)
    if not (np.isfinite(s) and s > 0):
        raise ParameterError(f"side of the base cube must be finite and > 0 (m), got {side!r}")
    arm = Arm.paper(base="free-floating", base_mass=m, base_inertia=[m * s * s / 6.0] * 3,
                    friction=friction, gravity=gravity)
    assert isinstance(arm, FloatingBaseArm)
    return arm


# ---------------------------------------------------------------------------- the arm
class FloatingBaseArm(Arm, base="free-floating"):
    """An arm on a free-floating base; joint-space methods give the reduced dynamics (3).

    Build it with ``Arm.from_urdf(..., base="free-floating")``, ``Arm.paper(...)``,
    ``Arm.from_example_robot_data(...)`` (same keyword) or :func:`space_paper`.

    Joint space (controllers), all of size ``n`` = the actuated arm joints, evaluated at
    zero total momentum and the neutral base pose (exact for any base pose, and for any
    uniform gravity; see the module docstring): :meth:`mass_matrix` = H*,
    :meth:`bias` = h*, :meth:`gravity_torque` = h*(q, 0) (zero: a falling system's joints
    feel no uniform gravity), :meth:`inverse_dynamics` / :meth:`rnea_batch`
    τ = H* q̈ + h* + F, :meth:`forward_dynamics` / :meth:`aba_batch`, :meth:`minv_batch`
    H*⁻¹ x.  Joint friction F(q̇) acts between two bodies of the system, so it is internal
    too and conserves momentum.

    Full state (the plant): :attr:`nq` = 7 + n, :attr:`nv` = 6 + n, :meth:`full_state`,
    :meth:`forward_dynamics_full` (and ``_batch``), :meth:`integrate` (and ``_batch``),
    :meth:`difference`, :meth:`tangent_rate_batch`, :meth:`rk4_step_batch` (a fourth-order
    step on the manifold), :meth:`joint_part`, :meth:`momentum`, :meth:`com`,
    :meth:`base_pose`, :meth:`base_attitude_angle`, :meth:`kinetic_energy`.

    Attributes (beyond :class:`~dsmc_pin.arm.Arm`'s): ``model`` is the full free-flyer
    model; ``base_link`` the URDF root link's name.  It is built by
    :class:`~dsmc_pin.arm.Arm`'s constructor, whose two hooks this class fills:
    :meth:`_check_model` (joint 1 a free-flyer, then scalar joints) and :meth:`_prepare`.
    """

    #: The plant stage tells the two kinds of arm apart by this flag.
    floating = True
    #: Joint 1 is the free-flyer; the arm's joints start at 2 and after the base's 6 velocities.
    _first_joint = 2
    _base_nv = 6

    def _check_model(self) -> None:
        model = self.model
        if model.njoints < 2 or model.joints[1].shortname() != "JointModelFreeFlyer":
            raise ModelError("a FloatingBaseArm needs a model whose first joint is a free flyer "
                             "(pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer()))")
        check_scalar_joints(model, first=self._first_joint)

    def _prepare(self) -> None:
        model = self.model
        self.nq = int(model.nq)
        self.nv = int(model.nv)
        self.base_link = root_link_name(model)
        self._q_base0 = np.array(pin.neutral(model)[:7])
        self._crba_fills_both = self._crba_symmetric()
        check_rotational_inertia(np.array(model.inertias[1].inertia), f"of the base link {self.base_link!r}")

    def _check_mass_matrix(self) -> None:
        lo, hi = self.lower_limits, self.upper_limits
        q = np.clip(np.zeros(self.n), lo, hi)
        M = self.mass_matrix(q)
        try:
            np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            raise ModelError(
                f"the reduced mass matrix at q = {q.tolist()} is not positive definite (eigenvalues "
                f"{np.linalg.eigvalsh(M).tolist()}): some joint moves a body with no inertia about its axis"
            ) from None

    # ------------------------------------------------------------------ info
    @property
    def name(self) -> str:
        fixed = "paper" if self.source.kind == "paper" else Arm.name.fget(self)  # type: ignore[attr-defined]
        return f"space-{fixed}"

    @property
    def lower_limits(self) -> np.ndarray:
        return np.array(self.model.lowerPositionLimit[7:])

    @property
    def upper_limits(self) -> np.ndarray:
        return np.array(self.model.upperPositionLimit[7:])

    @property
    def effort_limits(self) -> np.ndarray:
        return np.array(self.model.effortLimit[6:])

    @property
    def base_mass(self) -> float:
        """Mass of the base body (kg)."""
        return float(self.model.inertias[1].mass)

    @property
    def base_inertia(self) -> np.ndarray:
        """Rotational inertia of the base body about its COM, root link axes (kg·m², 3×3)."""
        return np.array(self.model.inertias[1].inertia)

    @property
    def base_com(self) -> np.ndarray:
        """COM of the base body in the root link frame (m)."""
        return np.array(self.model.inertias[1].lever)

    @property
    def total_mass(self) -> float:
        """Mass of the whole system, base and arm (kg)."""
        return float(sum(self.model.inertias[j].mass for j in range(1, self.model.njoints)))

    def __repr__(self) -> str:
        return (f"FloatingBaseArm({self.name!r}, n={self.n}, joints={self.joint_names}, "
                f"base_mass={self.base_mass:g} kg, gravity={self.gravity.tolist()})")

    # ------------------------------------------------------------------ the reduced model, batched
    def _full_q(self, Q: np.ndarray) -> np.ndarray:
        """(B, n) joint angles → (B, nq) configurations at the neutral base pose."""
        Qf = np.empty((Q.shape[0], self.nq))
        Qf[:, :7] = self._q_base0
        Qf[:, 7:] = Q
        return Qf

    def _crba(self, Qf: np.ndarray) -> np.ndarray:
        """H(Qf) for B configurations, (B, nv, nv), symmetric."""
        H = np.empty((Qf.shape[0], self.nv, self.nv))
        m, d = self.model, self.data
        for i in range(Qf.shape[0]):
            H[i] = pin.crba(m, d, Qf[i])
        if self._crba_fills_both:
            return H
        return np.triu(H) + np.swapaxes(np.triu(H, 1), -1, -2)

    def _crba_symmetric(self) -> bool:
        """Whether this Pinocchio's CRBA fills both triangles (some versions fill only the
        upper one); checked once on a configuration with non-zero couplings."""
        q = np.array(pin.neutral(self.model))
        q[7:] = np.linspace(0.3, 1.1, self.n)
        H = np.array(pin.crba(self.model, self.data, q))
        return bool(np.array_equal(H, H.T))

    @staticmethod
    def _solve_bb(H: np.ndarray, x: np.ndarray) -> np.ndarray:
        """H_bb⁻¹ x for stacks: H (B, nv, nv), x (B, 6) → (B, 6)."""
        return np.linalg.solve(H[:, :6, :6], x[..., None])[..., 0]

    def _zero_momentum_velocity(self, H: np.ndarray, V: np.ndarray) -> np.ndarray:
        """Eq. (2): (B, nv) velocities whose base part gives zero total momentum."""
        Vf = np.empty((V.shape[0], self.nv))
        Vf[:, :6] = -self._solve_bb(H, np.einsum("bij,bj->bi", H[:, :6, 6:], V))
        Vf[:, 6:] = V
        return Vf

    def _reduced_rnea(self, Q, V, A, threads=None) -> np.ndarray:
        """τ_m of eq. (3) without friction: full RNEA with v̇_b solved from the base rows."""
        if Q.shape[0] == 1:                                # one state: 2-D algebra, less overhead
            Qf = np.concatenate([self._q_base0, Q[0]])
            H = self._crba(Qf[None])[0]
            Hbb_inv = np.linalg.inv(H[:6, :6])
            Vf = np.concatenate([-Hbb_inv @ (H[:6, 6:] @ V[0]), V[0]])
            r = pin.rnea(self.model, self.data, Qf, Vf, np.concatenate([np.zeros(6), A[0]]))
            return (r[6:] - H[6:, :6] @ (Hbb_inv @ r[:6]))[None]
        Qf = self._full_q(Q)
        H = self._crba(Qf)
        Vf = self._zero_momentum_velocity(H, V)
        Af = np.zeros_like(Vf)
        Af[:, 6:] = A
        r = self._rnea_full(Qf, Vf, Af, threads)          # base rows: H_bm q̈ + h_b (≠ 0 yet)
        a_b = -self._solve_bb(H, r[:, :6])                 # the base acceleration that zeroes them
        return r[:, 6:] + np.einsum("bij,bj->bi", H[:, 6:, :6], a_b)

    def rnea_batch(self, Q: np.ndarray, V: np.ndarray, A: np.ndarray, threads: int | None = None) -> np.ndarray:
        """τ = H* q̈ + h* + F for B states at once; (B, n) in and out (eq. 3)."""
        tau = self._reduced_rnea(Q, V, A, threads)
        if not self.friction.is_zero:
            tau = tau + self.friction.torque(V)
        return tau

    def aba_batch(self, Q: np.ndarray, V: np.ndarray, TAU: np.ndarray, threads: int | None = None) -> np.ndarray:
        """q̈ = H*⁻¹(τ − F − h*) for B states: the full ABA with zero base wrench, joint rows."""
        if not self.friction.is_zero:
            TAU = TAU - self.friction.torque(V)
        if Q.shape[0] == 1:
            Qf = np.concatenate([self._q_base0, Q[0]])
            H = self._crba(Qf[None])[0]
            Vf = np.concatenate([-np.linalg.solve(H[:6, :6], H[:6, 6:] @ V[0]), V[0]])
            return pin.aba(self.model, self.data, Qf, Vf, np.concatenate([np.zeros(6), TAU[0]]), _WORLD)[6:][None]
        Qf = self._full_q(Q)
        Vf = self._zero_momentum_velocity(self._crba(Qf), V)
        Tf = np.zeros_like(Vf)
        Tf[:, 6:] = TAU
        return self._aba_full(Qf, Vf, Tf, threads)[:, 6:]

    def mass_product_batch(self, Q: np.ndarray, X: np.ndarray, threads: int | None = None) -> np.ndarray:
        """H*(q) x for B states: RNEA*(q, 0, x) − RNEA*(q, 0, 0) (at rest the reduced dynamics
        has no velocity terms, and the gravity terms cancel)."""
        Z = np.zeros_like(Q)
        return self._reduced_rnea(Q, Z, X, threads) - self._reduced_rnea(Q, Z, Z, threads)

    def minv_batch(self, Q: np.ndarray, X: np.ndarray, threads: int | None = None) -> np.ndarray:
        """H*⁻¹ x = (H⁻¹)_mm x (Schur complement identity), by two full ABAs at rest."""
        Qf = self._full_q(Q)
        Z = np.zeros((Q.shape[0], self.nv))
        Tf = Z.copy()
        Tf[:, 6:] = X
        return (self._aba_full(Qf, Z, Tf, threads) - self._aba_full(Qf, Z, Z, threads))[:, 6:]

    def _forward_dynamics_kernel(self, B: int, threads: int | None = None):
        """The fixed-base simulator's q̈ = fd(Q, V, TAU) on the reduced dynamics; for B = 1
        on 1-D arrays.  (Integrating it advances the joints exactly; the base pose is the
        full plant's business: :meth:`forward_dynamics_full_batch`.)"""
        if B != 1:
            return lambda Q, V, TAU: self.aba_batch(Q, V, TAU, threads)
        return lambda q, v, tau: self.aba_batch(q[None], v[None], tau[None], threads)[0]

    # ------------------------------------------------------------------ full-model kernels
    def _rnea_full(self, Qf, Vf, Af, threads=None) -> np.ndarray:
        return self._pinocchio_batch("rnea", Qf, Vf, Af, self.nv, threads)

    def _aba_full(self, Qf, Vf, Tf, threads=None) -> np.ndarray:
        return self._pinocchio_batch("aba", Qf, Vf, Tf, self.nv, threads)

    # ------------------------------------------------------------------ the reduced model, one state
    def mass_matrix(self, q) -> np.ndarray:
        """H*(q) = H_mm − H_mb H_bb⁻¹ H_bm, eq. (3) (kg·m²), symmetric."""
        q = self._vec("q", q)
        H = self._crba(self._full_q(q[None]))[0]
        Hs = H[6:, 6:] - H[6:, :6] @ np.linalg.solve(H[:6, :6], H[:6, 6:])
        return 0.5 * (Hs + Hs.T)

    def inverse_mass_matrix(self, q) -> np.ndarray:
        """H*(q)⁻¹ = (H⁻¹)_mm, the joint block of Pinocchio's ``computeMinverse``."""
        q = self._vec("q", q)
        Mi = pin.computeMinverse(self.model, self.data, self._full_q(q[None])[0])
        Mi = np.triu(Mi) + np.triu(Mi, 1).T
        return np.array(Mi[6:, 6:])

    def bias(self, q, v) -> np.ndarray:
        """h*(q, q̇) of eq. (3) at zero momentum, without friction (N·m)."""
        return self._reduced_rnea(self._vec("q", q)[None], self._vec("v", v)[None], np.zeros((1, self.n)))[0]

    def gravity_torque(self, q) -> np.ndarray:
        """h*(q, 0): the joint torque that holds a floating arm still.  Zero for any uniform
        gravity (module docstring); computed, not assumed.  (n,) or (B, n)."""
        Q = self._batch("q", q)
        single = Q is None
        if single:
            Q = self._vec("q", q)[None]
        G = self._reduced_rnea(Q, np.zeros_like(Q), np.zeros_like(Q))
        return G[0] if single else G

    def coriolis_matrix(self, q, v) -> np.ndarray:
        raise ModelError("coriolis_matrix is not available for a floating-base arm: use bias(q, v) = h* "
                         "(the reduced dynamics have no Pinocchio Coriolis matrix)")

    def forward_dynamics_derivatives(self, q, v, tau):
        raise ModelError("forward_dynamics_derivatives is not available for a floating-base arm; "
                         "differentiate forward_dynamics numerically")

    def inverse_dynamics(self, q, v, a) -> np.ndarray:
        """τ = H* q̈ + h* + F (eq. 3 plus friction), N·m."""
        q, v, a = self._vec("q", q), self._vec("v", v), self._vec("a", a)
        return self.rnea_batch(q[None], v[None], a[None])[0]

    def forward_dynamics(self, q, v, tau) -> np.ndarray:
        """q̈ = H*⁻¹ (τ − h* − F) (rad/s²), the joint part of the full ABA at zero momentum."""
        q, v, tau = self._vec("q", q), self._vec("v", v), self._vec("tau", tau)
        return self.aba_batch(q[None], v[None], tau[None])[0]

    def f(self, q, v) -> np.ndarray:
        """f(x) = −H*⁻¹ (h* + F), eq. (3) of the paper on the reduced dynamics."""
        q, v = self._vec("q", q), self._vec("v", v)
        return self.aba_batch(q[None], v[None], np.zeros((1, self.n)))[0]

    def g(self, q) -> np.ndarray:
        """g(x) = H*⁻¹."""
        return self.inverse_mass_matrix(q)

    def end_effector_position(self, q) -> np.ndarray:
        """Position (m) of :attr:`ee_frame` in the *base* frame at joint angles q."""
        pin.framesForwardKinematics(self.model, self.data, self._full_q(self._vec("q", q)[None])[0])
        return self.data.oMf[self._ee_id].translation.copy()

    # ------------------------------------------------------------------ the full state (plant)
    def end_effector_position_full(self, Qf) -> np.ndarray:
        """World position (m) of :attr:`ee_frame` for full configurations: (3,) or (B, 3)."""
        Qf = np.asarray(Qf, dtype=float)
        out = np.empty((Qf.reshape(-1, self.nq).shape[0], 3))
        for i, q in enumerate(Qf.reshape(-1, self.nq)):
            pin.framesForwardKinematics(self.model, self.data, q)
            out[i] = self.data.oMf[self._ee_id].translation
        return out[0] if Qf.ndim == 1 else out

    def check_configuration(self, Qf, key: str = "q") -> np.ndarray:
        """``Qf`` as a float (nq,) array with a unit quaternion; errors name ``key``.

        A quaternion within :data:`QUATERNION_TOL` of unit norm is normalised; further
        off is refused (it is not a rotation, and normalising would hide a typo).
        """
        try:
            a = np.array(Qf, dtype=float)
        except (TypeError, ValueError):
            raise DimensionError(f"{key} must be {self.nq} numbers (x, y, z, qx, qy, qz, qw, joints), "
                                 f"got {Qf!r}") from None
        if a.shape != (self.nq,):
            raise DimensionError(f"{key} must have shape ({self.nq},) (base position 3, quaternion 4, "
                                 f"{self.n} joints), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise DimensionError(f"{key} must be finite, got {a.tolist()}")
        a[3:7] = _unit_quaternion(a[3:7], f"{key} (quaternion entries 3:7, order qx, qy, qz, qw)")
        return a

    def full_state(self, q_m0, v_m0, base_pose=None, *, key: str = "base_pose") -> tuple[np.ndarray, np.ndarray]:
        """The full state (Qf, Vf) of joints at ``q_m0`` (rad) moving at ``v_m0`` (rad/s) with
        zero total momentum (eq. 2), the base at ``base_pose``.

        ``base_pose``: None (the world origin, identity attitude); 7 numbers
        ``(x, y, z, qx, qy, qz, qw)`` (m, unit quaternion in Pinocchio's order); a 4×4
        homogeneous transform; or a ``pinocchio.SE3``.  Errors name ``key``.
        """
        q = self._vec("q_m0", q_m0)
        v = self._vec("v_m0", v_m0)
        Qf = np.empty(self.nq)
        Qf[:7] = _pose7(base_pose, key)
        Qf[7:] = q
        H = self._crba(Qf[None])
        Vf = self._zero_momentum_velocity(H, v[None])[0]
        return Qf, Vf

    def joint_part(self, Qf, Vf) -> tuple[np.ndarray, np.ndarray]:
        """(q_m, q̇_m) of a full state; (nq,)/(nv,) or batches (B, nq)/(B, nv)."""
        return np.array(np.asarray(Qf)[..., 7:]), np.array(np.asarray(Vf)[..., 6:])

    def forward_dynamics_full(self, Qf, Vf, tau_m) -> np.ndarray:
        """dVf = (v̇_b, q̈_m), shape (nv,): the full ABA of eq. (1) with zero base wrench and
        joint torques τ_m − F(q̇_m)."""
        Qf = np.asarray(Qf, dtype=float)
        Vf = np.asarray(Vf, dtype=float)
        tau = self._vec("tau_m", tau_m)
        if Qf.shape != (self.nq,) or Vf.shape != (self.nv,):
            raise DimensionError(f"Qf and Vf must have shapes ({self.nq},) and ({self.nv},), "
                                 f"got {Qf.shape} and {Vf.shape}")
        return self.forward_dynamics_full_batch(Qf[None], Vf[None], tau[None])[0]

    def forward_dynamics_full_batch(self, Qf: np.ndarray, Vf: np.ndarray, TAU: np.ndarray,
                                    threads: int | None = None) -> np.ndarray:
        """dVf for B states, (B, nq), (B, nv), (B, n) → (B, nv); inputs trusted."""
        if not self.friction.is_zero:
            TAU = TAU - self.friction.torque(Vf[:, 6:])
        Tf = np.zeros((Qf.shape[0], self.nv))
        Tf[:, 6:] = TAU
        return self._aba_full(Qf, Vf, Tf, threads)

    def integrate(self, Qf, dV) -> np.ndarray:
        """Qf ⊕ dV (``pinocchio.integrate``): the base moves along the screw exp(dV_b) of SE(3)
        in its own frame, the joints by q_m + dV_m.  dV is a velocity times a time (nv,)."""
        return np.array(pin.integrate(self.model, np.asarray(Qf, dtype=float), np.asarray(dV, dtype=float)))

    def integrate_batch(self, Qf: np.ndarray, dV: np.ndarray) -> np.ndarray:
        """:meth:`integrate` for (B, nq), (B, nv) → (B, nq)."""
        out = np.empty_like(Qf, dtype=float)
        m = self.model
        for i in range(Qf.shape[0]):
            out[i] = pin.integrate(m, Qf[i], dV[i])
        return out

    def tangent_rate_batch(self, Q0: np.ndarray, U: np.ndarray, V: np.ndarray) -> np.ndarray:
        """U̇ = (∂(Q0 ⊕ U)/∂U)⁻¹ Vf: the rate of the chart coordinates U of Q = Q0 ⊕ U moving
        with velocity Vf, (B, nq), (B, nv), (B, nv) → (B, nv) (``pinocchio.dIntegrate``).

        In the chart U ↦ Q0 ⊕ U the equations of motion are an ODE on a vector space, so a
        Runge–Kutta method keeps its order there; stages Q0 ⊕ h·k_i that skip this map
        (U̇ ≈ Vf) lose it on SE(3) (:meth:`rk4_step_batch`, docs/floating_base.md).
        """
        B = Q0.shape[0]
        J = np.empty((B, self.nv, self.nv))
        m = self.model
        for i in range(B):
            J[i] = pin.dIntegrate(m, Q0[i], U[i], pin.ARG1)
        return np.linalg.solve(J, V[..., None])[..., 0]

    def rk4_step_batch(self, Qf: np.ndarray, Vf: np.ndarray, TAU, h: float,
                       threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One classical RK4 step of the full dynamics (1).

        Runs in the chart U ↦ Qf ⊕ U around the step's start (:meth:`tangent_rate_batch`),
        so it is fourth order on SE(3) × Rⁿ, and the quaternion stays unit to round-off.
        ``TAU`` is the joint torque (B, n) held over the step, or a tuple ``(u1, u2, u4)``
        of the torques at t, t + h/2 (stages 2 and 3) and t + h (the plant stage's
        convention).  (B, nq), (B, nv), h in s → (Qf', Vf').
        """
        from .integrators import Chart, get_stepper

        inputs = TAU if isinstance(TAU, tuple) else (TAU, TAU, TAU)
        chart = Chart(self.integrate_batch, self.tangent_rate_batch)
        fd = lambda Q, V, u: self.forward_dynamics_full_batch(Q, V, u, threads)  # noqa: E731
        return get_stepper("rk4").step(fd, chart, Qf, Vf, inputs, h)

    def difference(self, Q0, Q1) -> np.ndarray:
        """The tangent vector dV with Q0 ⊕ dV = Q1 (``pinocchio.difference``); (nq,) or (B, nq)."""
        Q0, Q1 = np.asarray(Q0, dtype=float), np.asarray(Q1, dtype=float)
        if Q0.ndim == 1:
            return np.array(pin.difference(self.model, Q0, Q1))
        return np.stack([pin.difference(self.model, a, b) for a, b in zip(Q0, Q1, strict=False)])

    def momentum(self, Qf, Vf) -> np.ndarray:
        """Total spatial momentum (L, K_O) about the world origin, world axes: (6,) or (B, 6).

        L = Σ m_i ċ_i (N·s); K_O = K_G + c × L (N·m·s) with K_G Pinocchio's centroidal
        angular momentum (``computeCentroidalMomentum``) and c the system COM.
        """
        Qf, Vf = np.asarray(Qf, dtype=float), np.asarray(Vf, dtype=float)
        single = Qf.ndim == 1
        Qb, Vb = np.atleast_2d(Qf), np.atleast_2d(Vf)
        out = np.empty((Qb.shape[0], 6))
        m, d = self.model, self.data
        for i in range(Qb.shape[0]):
            hg = pin.computeCentroidalMomentum(m, d, Qb[i], Vb[i])
            c = d.com[0]
            out[i, :3] = hg.linear
            out[i, 3:] = hg.angular + np.cross(c, hg.linear)
        return out[0] if single else out

    def com(self, Qf) -> np.ndarray:
        """Centre of mass of the whole system in the world (m): (3,) or (B, 3)."""
        Qf = np.asarray(Qf, dtype=float)
        if Qf.ndim == 1:
            return np.array(pin.centerOfMass(self.model, self.data, Qf))
        return np.stack([pin.centerOfMass(self.model, self.data, q) for q in Qf])

    def base_pose(self, Qf) -> np.ndarray:
        """The base's pose in the world as a 4×4 homogeneous transform: (4, 4) or (B, 4, 4)."""
        Qf = np.asarray(Qf, dtype=float)
        if Qf.ndim == 1:
            return pin.XYZQUATToSE3(Qf[:7]).homogeneous
        return np.stack([pin.XYZQUATToSE3(q[:7]).homogeneous for q in Qf])

    def base_attitude_angle(self, Qf, reference=None) -> np.ndarray:
        """Rotation angle (rad) of the base from ``reference`` (a pose as in :meth:`full_state`;
        identity if None): ‖log(R_ref⁻¹ R)‖.  Scalar or (B,)."""
        Qf = np.asarray(Qf, dtype=float)
        R0 = pin.XYZQUATToSE3(_pose7(reference, "reference")).rotation
        Qb = np.atleast_2d(Qf)
        out = np.array([np.linalg.norm(pin.log3(R0.T @ pin.XYZQUATToSE3(q[:7]).rotation)) for q in Qb])
        return out[0] if Qf.ndim == 1 else out

    def kinetic_energy(self, Qf, Vf) -> float:
        """½ Vfᵀ H Vf (J)."""
        return float(pin.computeKineticEnergy(self.model, self.data, np.asarray(Qf, dtype=float),
                                              np.asarray(Vf, dtype=float)))


def _unit_quaternion(quat, key: str) -> np.ndarray:
    quat = np.asarray(quat, dtype=float)
    norm = float(np.linalg.norm(quat))
    if not abs(norm - 1.0) <= QUATERNION_TOL:
        hint = f"; normalised it is {(quat / norm).tolist()}" if norm > 0 and np.isfinite(norm) else ""
        raise ParameterError(f"{key} must be a unit quaternion (norm 1 within {QUATERNION_TOL:g}), "
                             f"got {quat.tolist()} with norm {norm!r}{hint}")
    return quat / norm


def _pose7(pose, key: str) -> np.ndarray:
    """A base pose as (x, y, z, qx, qy, qz, qw) with a unit quaternion; errors name ``key``."""
    if pose is None:
        return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    if isinstance(pose, pin.SE3):
        return np.array(pin.SE3ToXYZQUAT(pose))
    try:
        a = np.asarray(pose, dtype=float)
    except (TypeError, ValueError):
        raise DimensionError(f"{key} must be 7 numbers (x, y, z, qx, qy, qz, qw) or a 4×4 transform, "
                             f"got {pose!r}") from None
    if not np.all(np.isfinite(a)):
        raise DimensionError(f"{key} must be finite, got {a.tolist()}")
    if a.shape == (7,):
        out = a.copy()
        out[3:] = _unit_quaternion(a[3:], f"{key} quaternion (entries 3:7, order qx, qy, qz, qw)")
        return out
    if a.shape == (4, 4):
        R = a[:3, :3]
        if (not np.allclose(R.T @ R, np.eye(3), rtol=0, atol=1e-9) or abs(np.linalg.det(R) - 1) > 1e-9
                or not np.allclose(a[3], [0, 0, 0, 1], rtol=0, atol=0)):
            raise ParameterError(f"{key} must be a rigid transform (orthonormal rotation with det 1, "
                                 f"last row 0 0 0 1), got {a.tolist()}")
        return np.array(pin.SE3ToXYZQUAT(pin.SE3(R, a[:3, 3])))
    raise DimensionError(f"{key} must be 7 numbers (x, y, z, qx, qy, qz, qw) or a 4×4 transform, "
                         f"got shape {a.shape}")
