"""The arm: a Pinocchio model and data, and every dynamics quantity controllers need.

The plant is the paper's eq. (1)–(2)

    M(q) q̈ + C(q, q̇) q̇ + G(q) + F(q̇) = τ,        τ = u_f + u_d,

and eq. (3) writes it as q̈ = f(x) + g(x) τ with f = -M⁻¹(C q̇ + G + F), g = M⁻¹.
Pinocchio supplies M (CRBA), h = C q̇ + G (RNEA / ``nonLinearEffects``), G
(``computeGeneralizedGravity``), q̈ (ABA), M⁻¹ (``computeMinverse``) and the ABA
derivatives.  Friction F is added explicitly because Pinocchio's ABA and RNEA ignore
``model.friction`` and ``model.damping``.

An :class:`Arm` is built from a URDF, from the bundled paper arm (:meth:`Arm.paper`),
or from an example-robot-data robot by name (:meth:`Arm.from_example_robot_data`), with
optional locked joints and gravity vector.  It can be rebuilt anywhere from its
:attr:`Arm.source` (that is how it travels to Dask workers).

Every builder also takes ``base="free-floating"`` (with ``base_mass``, ``base_inertia``,
``base_com``): the arm is then mounted on a free-flying base and the builder returns a
:class:`dsmc_pin.floating.FloatingBaseArm`, which presents the same joint-space methods
on the arm's *reduced* (generalized-inertia) dynamics; see ``docs/floating_base.md``.
The builders find the class of each base in one table that each subclass of
:class:`Arm` enters when it declares its base (``class FloatingBaseArm(Arm,
base="free-floating")``), so this module never imports :mod:`dsmc_pin.floating`; the
package imports it with the arm (``dsmc_pin/__init__.py``).

Loading (URDF checks, the Pinocchio model, locked joints, the geometry built when first
used, :class:`ArmSource`) lives in :mod:`dsmc_pin.arm_loading`; this module holds the
dynamics.

Two families of methods:

* single-state methods (``mass_matrix(q)`` ...) validate their inputs and are the
  public API;
* batched methods (``rnea_batch(Q, V, A)`` ...) take arrays of shape (B, n), run
  Pinocchio's OpenMP ``rneaInParallel`` / ``abaInParallel`` on all cores for large
  batches, and trust their inputs (the simulator validates once at its boundary).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pinocchio as pin

from .arm_loading import (
    BASE_KINDS,
    CONTINUOUS_LIMIT,
    ArmGeometry,
    ArmSource,
    base_source_fields,
    check_base,
    check_scalar_joints,
    default_threads,
    example_robot,
    example_robot_names,
    gravity_vector,
    joint_unit,
    load_model,
)
from .errors import DimensionError, ModelError, ParameterError, UnknownNameError
from .friction import JointFriction
from .urdf import paper_urdf_path

#: ABA in the WORLD convention, the one Pinocchio's abaInParallel uses: the simulator's
#: single-scenario and batched paths then give bit-identical accelerations (LOCAL differs
#: by ~1e-14 on the paper arm, 1e-11 on a Panda).  The single-state methods
#: (forward_dynamics, f) keep Pinocchio's default LOCAL, the more precise of the two.
_WORLD = pin.Convention.WORLD

__all__ = ["BASE_KINDS", "PAPER_GRAVITY", "Arm", "ArmSource", "default_threads", "example_robot_names"]

#: The paper's gravitational acceleration (Section 4), m/s², along -z of the world.
PAPER_GRAVITY = np.array([0.0, 0.0, -9.8])


# Batches at least this large use Pinocchio's OpenMP routines; smaller ones a loop.
_PARALLEL_MIN_BATCH = 8
# ... with at most one thread per this many states (see Arm._parallel).
_MIN_PER_THREAD = 32


def scaled_model(model, scale, n: int, first_joint: int) -> tuple:
    """A copy of ``model`` whose n moving bodies from joint ``first_joint`` on have mass
    and rotational inertia times ``scale`` (a scalar or n factors, checked), and the
    factors as an (n,) array.  The COM of each body is kept."""
    s = np.asarray(scale, dtype=float)
    if s.ndim == 0 or s.shape == (1,):          # one factor for every body
        s = np.full(n, float(s.reshape(-1)[0]))
    if s.shape != (n,):
        raise DimensionError(f"mass scale must be a scalar or have {n} entries, got shape {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ParameterError(f"mass scale factors must be finite and > 0, got {s.tolist()}")
    out = pin.Model(model)
    for k in range(n):
        j = first_joint + k
        inert = out.inertias[j]
        out.inertias[j] = pin.Inertia(inert.mass * s[k], inert.lever.copy(), inert.inertia * s[k])
    return out, s


class Arm:
    """A fixed-base serial (or tree) arm with n scalar joints, dynamics by Pinocchio.

    Do not call the constructor directly; use :meth:`from_urdf`, :meth:`paper`,
    :meth:`from_example_robot_data` or :meth:`from_source`.

    Attributes
    ----------
    model, data : pinocchio.Model, pinocchio.Data
    visual_model, collision_model : pinocchio.GeometryModel or None
        Geometry for viewers (reduced along with the model when joints are locked), built
        when first read; None when it could not be built (:attr:`geometry_error`).
    n : int
        Number of joints (nq == nv).
    joint_names : list[str]
    joint_units : tuple[str, ...]
        ``"rad"`` or ``"m"`` (prismatic) per joint: the unit of q (and of q̇, q̈ per s).
    continuous : (n,) bool
        The continuous (unbounded revolute) joints of the URDF, loaded as revolute joints
        of the same axis without limits; their errors are angle differences.
    friction : JointFriction
        Sized to the joints (one number given is every joint's).
    source : ArmSource
    urdf_path : pathlib.Path or None
    ee_frame : str
        Frame used as the end effector (the last body frame unless set).
    """

    #: False: a fixed base (:class:`~dsmc_pin.floating.FloatingBaseArm` says True).
    floating = False
    #: The model's first actuated joint (0 is the universe; a floating base's is 2).
    _first_joint: ClassVar[int] = 1
    #: Velocity entries of the base ahead of the joints' (6 for a free-flyer).
    _base_nv: ClassVar[int] = 0

    def __init_subclass__(cls, base: str | None = None, **kwargs):
        """``class FloatingBaseArm(Arm, base="free-floating")``: the builders make this
        class for that value of ``base``."""
        super().__init_subclass__(**kwargs)
        if base is not None:
            _ARM_CLASSES[check_base(base)] = cls

    def __init__(self, model, visual_model=None, collision_model=None, *, source: ArmSource,
                 urdf_path: Path | None, package_dirs: Sequence[str] = (),
                 friction: JointFriction | None = None, ee_frame: str | None = None,
                 geometry: ArmGeometry | None = None):
        self.model = model
        # ``geometry`` builds the visual and collision models when first read; models
        # given directly are used as they are.
        self._geometry = geometry if geometry is not None else ArmGeometry.given(visual_model, collision_model)
        self.source = source
        self.urdf_path = urdf_path
        self.package_dirs = tuple(str(p) for p in package_dirs)
        self._check_model()
        self.n = model.nv - self._base_nv
        joints = range(self._first_joint, model.njoints)
        self.joint_names = [model.names[j] for j in joints]
        self.joint_units = tuple(joint_unit(model.joints[j]) for j in joints)
        #: (n,) bool: the continuous joints (loaded as their revolute twins, whose angle
        #: limits are ±CONTINUOUS_LIMIT: :func:`~dsmc_pin.arm_loading.revolute_twin_xml`).
        self.continuous = np.array([float(model.upperPositionLimit[model.joints[j].idx_q]) >= CONTINUOUS_LIMIT
                                    and float(model.lowerPositionLimit[model.joints[j].idx_q]) <= -CONTINUOUS_LIMIT
                                    for j in joints], dtype=bool)
        self.friction = JointFriction.none(self.n) if friction is None else friction.for_joints(self.n)
        self.data = model.createData()
        self.ee_frame = ee_frame or self._default_ee_frame()
        if not model.existFrame(self.ee_frame):
            raise UnknownNameError(f"unknown end-effector frame {self.ee_frame!r}; frames of this model: "
                                   f"{[f.name for f in model.frames]}")
        self._ee_id = model.getFrameId(self.ee_frame)
        self._pool = None
        self._pool_threads = 0
        self._massless: tuple | None = None     # gravity-free copy: (model, data, pool, pool threads)
        self._massless_of: Any = None           # the model object it was copied from
        self._native: dict[int, tuple] = {}     # native-bridge handles per thread (native_handles)
        self._prepare()
        self._check_mass_matrix()

    # ------------------------------------------------------------------ geometry
    @property
    def visual_model(self):
        """The visual ``pinocchio.GeometryModel`` (built on first read), or None."""
        return self._geometry.visual

    @visual_model.setter
    def visual_model(self, value) -> None:
        self._geometry = ArmGeometry.given(value, self.collision_model, self._geometry.missing)

    @property
    def collision_model(self):
        """The collision ``pinocchio.GeometryModel`` (built on first read), or None."""
        return self._geometry.collision

    @collision_model.setter
    def collision_model(self, value) -> None:
        self._geometry = ArmGeometry.given(self.visual_model, value, self._geometry.missing)

    @property
    def geometry_error(self) -> str | None:
        """Why the geometry could not be built (viewers then draw a stick figure), or None."""
        return self._geometry.error

    @property
    def missing_meshes(self) -> tuple:
        """The URDF's meshes that were not found (:class:`dsmc_pin.urdf.MissingMesh`):
        warned about at load time, left out of the geometry."""
        return self._geometry.missing

    # ------------------------------------------------------------------ builders
    @classmethod
    def paper(cls, *, gravity: Sequence[float] | None = None,
              friction: JointFriction | None = None, base: str = "fixed",
              base_mass: float | None = None, base_inertia=None, base_com=None) -> Arm:
        """The paper's two-link arm (``urdf/two_link.urdf``).

        Fixed base: g = 9.8 m/s² by default (the paper's Section 4).  With
        ``base="free-floating"`` the arm sits on a free-flying base whose mass (kg) and
        inertia must be given (the bundled URDF's base link has none); gravity is then
        zero by default.  :func:`dsmc_pin.floating.space_paper` builds the 50 kg, 1 m
        cube base of the ``space-paper`` arm.
        """
        g = PAPER_GRAVITY if gravity is None and check_base(base) == "fixed" else gravity
        return cls._from_urdf_file(paper_urdf_path(), (), None, g, friction, kind="paper",
                                   base=base, base_mass=base_mass, base_inertia=base_inertia,
                                   base_com=base_com)

    @classmethod
    def from_urdf(cls, path: str | os.PathLike, *, package_dirs: Sequence[str] = (),
                  locked_joints: Sequence[str] | Mapping[str, float | None] | None = None,
                  gravity: Sequence[float] | None = None,
                  friction: JointFriction | None = None, ee_frame: str | None = None,
                  base: str = "fixed", base_mass: float | None = None, base_inertia=None,
                  base_com=None) -> Arm:
        """Load an arm from a URDF file.

        A ``<mimic>`` joint (one that follows another, e.g. a gripper's second finger) is
        refused unless it is locked: Pinocchio's ABA, which the plant integrates, has no
        mimic joints, and loading it as an independent actuated joint would simulate
        another robot (:func:`dsmc_pin.arm_loading.check_mimic_joints`;
        ``docs/file_formats.md``).  A file the URDF parser refuses raises a
        :class:`~dsmc_pin.errors.ModelError` that quotes the parser's reason.

        Parameters
        ----------
        path : URDF file.
        package_dirs : folders that ``package://`` and relative mesh paths are looked for in
            (then the URDF's own folder, then ``ROS_PACKAGE_PATH``).  A mesh that is not
            found gives one :class:`~dsmc_pin.urdf.MeshNotFoundWarning` naming the link, the
            file and the paths looked for; the arm loads (the dynamics need no meshes) and
            viewers draw the other links (:attr:`missing_meshes`).
        locked_joints : joint names to lock at their neutral value (0), or
            ``{name: value}`` (rad or m; a value of None also means neutral).
        gravity : world gravity vector, shape (3,), m/s²; Pinocchio's (0, 0, -9.81) if None
            for a fixed base, zero for a floating base.
        friction : joint friction, zero if None; one number is every joint's.
        base : ``"fixed"`` (the root link is bolted to the world) or ``"free-floating"``
            (Pinocchio's free-flyer root joint; returns a
            :class:`~dsmc_pin.floating.FloatingBaseArm`).
        base_mass : kg, > 0.  Floating base only: replaces the mass of the base body (the
            URDF's root link with every link fixed to it).
        base_inertia : kg·m², 3×3 symmetric positive definite about the base COM in the
            root link's axes, or its 3 diagonal entries.  Replaces the base body's.
        base_com : m, (3,), the base COM in the root link frame.  Replaces the base body's.
        """
        return cls._from_urdf_file(Path(path), package_dirs, locked_joints, gravity, friction,
                                   kind="urdf", ee_frame=ee_frame, base=base, base_mass=base_mass,
                                   base_inertia=base_inertia, base_com=base_com)

    @classmethod
    def from_example_robot_data(cls, name: str, *,
                                locked_joints: Sequence[str] | Mapping[str, float | None] | None = None,
                                gravity: Sequence[float] | None = None,
                                friction: JointFriction | None = None,
                                ee_frame: str | None = None, base: str = "fixed",
                                base_mass: float | None = None, base_inertia=None,
                                base_com=None) -> Arm:
        """Load an example-robot-data robot by name (``"ur5"``, ``"panda"``, ...).

        Joints listed in ``locked_joints`` without a value (or with None) are locked at
        the robot's reference posture (e.g. the Panda's fingers, which must be locked:
        the second mimics the first).  ``base`` and the base parameters are as in
        :meth:`from_urdf`.
        """
        robot = example_robot(name)
        if robot.free_flyer and check_base(base) == "fixed":
            raise ModelError(f"example-robot-data robot {name!r} has a floating base; dsmc-pin controls "
                             "fixed-base arms unless base='free-floating' is given")
        return cls._from_urdf_file(robot.urdf_path, robot.package_dirs, locked_joints, gravity, friction,
                                   kind="example-robot-data", name=name, ee_frame=ee_frame,
                                   reference=robot.reference, base=base, base_mass=base_mass,
                                   base_inertia=base_inertia, base_com=base_com)

    @classmethod
    def from_source(cls, source: ArmSource | Mapping) -> Arm:
        """Rebuild an arm from :attr:`source` (or its ``to_dict()``)."""
        if not isinstance(source, ArmSource):
            source = ArmSource.from_dict(source)
        friction = None
        if source.friction is not None:
            friction = JointFriction(np.array(source.friction[0]), np.array(source.friction[1]), source.friction[2])
        locked = dict(source.locked_joints) or None
        base: dict[str, Any] = {"base": source.base, "base_mass": source.base_mass,
                                "base_inertia": source.base_inertia, "base_com": source.base_com}
        arm: Arm
        if source.kind == "paper":
            if locked:
                raise ParameterError("locked_joints cannot be used with the paper arm (it has two joints, "
                                     "both controlled); use kind 'urdf' with the bundled URDF instead")
            arm = cls.paper(gravity=source.gravity, friction=friction, **base)
        elif source.kind == "urdf":
            arm = cls.from_urdf(source.name, package_dirs=source.package_dirs, locked_joints=locked,
                                gravity=source.gravity, friction=friction, ee_frame=source.ee_frame, **base)
        elif source.kind == "example-robot-data":
            arm = cls.from_example_robot_data(source.name, locked_joints=locked, gravity=source.gravity,
                                              friction=friction, ee_frame=source.ee_frame, **base)
        else:
            raise UnknownNameError(f"unknown arm source kind {source.kind!r}; "
                                   "valid kinds: ['paper', 'urdf', 'example-robot-data']")
        if source.mass_scale is not None:
            arm = arm.with_scaled_masses(source.mass_scale)
        return arm

    @staticmethod
    def class_for_base(base: str) -> type[Arm]:
        """The class the builders make for ``base`` (:data:`BASE_KINDS`)."""
        base = check_base(base)
        if base not in _ARM_CLASSES:    # pragma: no cover - dsmc_pin/__init__.py imports every kind
            raise ModelError(f"no arm class for base {base!r} is loaded: import dsmc_pin.floating")
        return _ARM_CLASSES[base]

    @classmethod
    def _from_urdf_file(cls, path: Path, package_dirs, locked_joints, gravity, friction, *,
                        kind: str, name: str | None = None, ee_frame: str | None = None,
                        reference: Mapping[str, float] | None = None, base: str = "fixed",
                        base_mass=None, base_inertia=None, base_com=None) -> Arm:
        klass = cls.class_for_base(base)
        loaded = load_model(path, package_dirs, locked_joints, reference, base=base, base_mass=base_mass,
                            base_inertia=base_inertia, base_com=base_com)
        model = loaded.model
        if klass.floating:
            # In orbit: a floating base falls freely, and its joint dynamics do not feel
            # a uniform gravity field at all (docs/floating_base.md), so zero is the default.
            g = gravity_vector(gravity if gravity is not None else (0.0, 0.0, 0.0))
        else:
            g = gravity_vector(gravity)
        if g is not None:
            model.gravity.linear = g
        # The source records the friction in effect: one number given becomes every joint's.
        fr = None if friction is None else friction.for_joints(model.nv - klass._base_nv)
        src = ArmSource(
            kind=kind,
            name=name if name is not None else ("" if kind == "paper" else str(loaded.path)),
            package_dirs=tuple(loaded.package_dirs) if kind == "urdf" else (),
            locked_joints=tuple(loaded.locked),
            gravity=None if gravity is None or g is None else tuple(float(x) for x in g),
            friction=(None if fr is None
                      else (tuple(fr.viscous.tolist()), tuple(fr.coulomb.tolist()), fr.coulomb_velocity)),
            ee_frame=ee_frame,
            **base_source_fields(base, base_mass, base_inertia, base_com),
        )
        return klass(model, source=src, urdf_path=loaded.path, package_dirs=loaded.package_dirs,
                     friction=fr, ee_frame=ee_frame, geometry=loaded.geometry)

    def __reduce__(self):
        return (Arm.from_source, (self.source,))

    # ------------------------------------------------------------------ copies
    def with_scaled_masses(self, scale: float | Sequence[float]) -> Arm:
        """A copy whose moving bodies have mass and rotational inertia times ``scale``.

        ``scale`` is one factor or one per joint (body j is the one joint j moves; a
        floating base's own body is not scaled).  The COM of each body is kept.  Used for
        model mismatch: the controller's arm can differ from the plant's.
        (:func:`dsmc_pin.urdf.write_scaled_urdf` writes the same perturbation as a URDF
        file.)
        """
        model, s = scaled_model(self.model, scale, self.n, first_joint=self._first_joint)
        prev = np.ones(self.n) if self.source.mass_scale is None else np.asarray(self.source.mass_scale)
        return self._copy(model, self.source.with_changes(mass_scale=tuple((prev * s).tolist())), self.friction)

    def with_friction(self, friction: JointFriction) -> Arm:
        """A copy with another friction model (one number is every joint's)."""
        friction = friction.for_joints(self.n)
        src = self.source.with_changes(friction=(
            tuple(friction.viscous.tolist()), tuple(friction.coulomb.tolist()), friction.coulomb_velocity))
        return self._copy(pin.Model(self.model), src, friction)

    def _copy(self, model, src: ArmSource, friction: JointFriction) -> Arm:
        """An arm of this class on ``model``, sharing this one's geometry."""
        return type(self)(model, source=src, urdf_path=self.urdf_path, package_dirs=self.package_dirs,
                          friction=friction, ee_frame=self.ee_frame, geometry=self._geometry)

    # ------------------------------------------------------------------ checks
    def _check_model(self) -> None:
        """The model's joints are the controllers' kind (before any size is read)."""
        check_scalar_joints(self.model, first=self._first_joint)

    def _prepare(self) -> None:
        """What a kind of base computes once from its model (nothing for a fixed base)."""

    def _check_mass_matrix(self) -> None:
        q = np.clip(pin.neutral(self.model), self.model.lowerPositionLimit, self.model.upperPositionLimit)
        M = self.mass_matrix(q)
        try:
            np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            raise ModelError(
                f"the mass matrix at q = {q.tolist()} is not positive definite (eigenvalues "
                f"{np.linalg.eigvalsh(M).tolist()}): some joint moves a body with no inertia about its axis"
            ) from None

    def _default_ee_frame(self) -> str:
        for f in reversed(self.model.frames):
            if f.type == pin.FrameType.BODY:
                return f.name
        return self.model.frames[len(self.model.frames) - 1].name

    def _vec(self, name: str, x) -> np.ndarray:
        try:
            a = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise DimensionError(f"{name} must be {self.n} numbers, got {x!r}") from None
        if a.shape != (self.n,):
            raise DimensionError(f"{name} must have shape ({self.n},) for this {self.n}-joint arm, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise DimensionError(f"{name} must be finite, got {a.tolist()}")
        return a

    def _batch(self, name: str, x) -> np.ndarray | None:
        """``x`` as a checked (B, n) array, or None when it is not two-dimensional."""
        try:
            a = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise DimensionError(f"{name} must be {self.n} numbers or a (B, {self.n}) array, got {x!r}") from None
        if a.ndim != 2:
            return None
        if a.shape[1] != self.n or a.shape[0] < 1:
            raise DimensionError(f"{name} must have shape ({self.n},) or (B, {self.n}) for this {self.n}-joint arm, "
                                 f"got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise DimensionError(f"{name} must be finite")
        return a

    # ------------------------------------------------------------------ info
    @property
    def name(self) -> str:
        if self.source.kind == "paper":
            return "paper-two-link"
        return self.source.name if self.source.kind == "example-robot-data" else Path(self.source.name).stem

    @property
    def gravity(self) -> np.ndarray:
        return np.array(self.model.gravity.linear)

    @property
    def lower_limits(self) -> np.ndarray:
        return np.array(self.model.lowerPositionLimit)

    @property
    def upper_limits(self) -> np.ndarray:
        return np.array(self.model.upperPositionLimit)

    @property
    def effort_limits(self) -> np.ndarray:
        return np.array(self.model.effortLimit)

    def joint_index(self, joint: int | str) -> int:
        """Index (0..n-1) of a joint given by index or name; errors list the valid ones."""
        if isinstance(joint, (int, np.integer)) and not isinstance(joint, bool):
            if 0 <= int(joint) < self.n:
                return int(joint)
            raise UnknownNameError(f"joint index {joint} out of range; this arm has joints 0..{self.n - 1} "
                                   f"({self.joint_names})")
        if isinstance(joint, str) and joint in self.joint_names:
            return self.joint_names.index(joint)
        raise UnknownNameError(f"unknown joint {joint!r}; valid joints: {self.joint_names} or 0..{self.n - 1}")

    def __repr__(self) -> str:
        return f"Arm({self.name!r}, n={self.n}, joints={self.joint_names}, gravity={self.gravity.tolist()})"

    # ------------------------------------------------------------------ dynamics (single state)
    def mass_matrix(self, q) -> np.ndarray:
        """M(q) by CRBA (symmetrised: Pinocchio fills the upper triangle). Eq. (1)."""
        q = self._vec("q", q)
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def inverse_mass_matrix(self, q) -> np.ndarray:
        """M(q)⁻¹ = g(x) of eq. (3), by Pinocchio's ``computeMinverse``."""
        q = self._vec("q", q)
        Mi = pin.computeMinverse(self.model, self.data, q)
        return np.triu(Mi) + np.triu(Mi, 1).T

    def bias(self, q, v) -> np.ndarray:
        """h(q, q̇) = C(q, q̇) q̇ + G(q) (``nonLinearEffects``), without friction."""
        return pin.nonLinearEffects(self.model, self.data, self._vec("q", q), self._vec("v", v)).copy()

    def gravity_torque(self, q) -> np.ndarray:
        """G(q) of eq. (1), N·m: ``q`` of shape (n,) gives (n,), a batch (B, n) gives (B, n)."""
        Q = self._batch("q", q)
        if Q is None:
            return pin.computeGeneralizedGravity(self.model, self.data, self._vec("q", q)).copy()
        G = np.empty_like(Q)
        for i in range(Q.shape[0]):
            G[i] = pin.computeGeneralizedGravity(self.model, self.data, Q[i])
        return G

    def coriolis_matrix(self, q, v) -> np.ndarray:
        """C(q, q̇) (Pinocchio's choice, for which Ṁ − 2C is skew-symmetric)."""
        return pin.computeCoriolisMatrix(self.model, self.data, self._vec("q", q), self._vec("v", v)).copy()

    def friction_torque(self, v) -> np.ndarray:
        """F(q̇) of eq. (1)."""
        return self.friction.torque(self._vec("v", v))

    def inverse_dynamics(self, q, v, a) -> np.ndarray:
        """τ = M q̈ + C q̇ + G + F (RNEA plus friction)."""
        q, v, a = self._vec("q", q), self._vec("v", v), self._vec("a", a)
        return pin.rnea(self.model, self.data, q, v, a) + self.friction.torque(v)

    def forward_dynamics(self, q, v, tau) -> np.ndarray:
        """q̈ = M⁻¹(τ − C q̇ − G − F) by ABA (friction moved to the torque side)."""
        q, v, tau = self._vec("q", q), self._vec("v", v), self._vec("tau", tau)
        return pin.aba(self.model, self.data, q, v, tau - self.friction.torque(v)).copy()

    def forward_dynamics_derivatives(self, q, v, tau) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(∂q̈/∂q, ∂q̈/∂q̇, ∂q̈/∂τ = M⁻¹) by ``computeABADerivatives``, friction included."""
        q, v, tau = self._vec("q", q), self._vec("v", v), self._vec("tau", tau)
        dq, dv, dtau = pin.computeABADerivatives(self.model, self.data, q, v, tau - self.friction.torque(v))
        dq, dv = np.array(dq), np.array(dv)
        dtau = np.triu(dtau) + np.triu(dtau, 1).T
        if not self.friction.is_zero:
            dv = dv - dtau * self.friction.dtorque_dv(v)[None, :]
        return dq, dv, dtau

    def f(self, q, v) -> np.ndarray:
        """f(x) = −M⁻¹(q) [C(q, q̇) q̇ + G(q) + F(q̇)], eq. (3): the drift (ABA with τ = 0)."""
        q, v = self._vec("q", q), self._vec("v", v)
        return pin.aba(self.model, self.data, q, v, -self.friction.torque(v)).copy()

    def g(self, q) -> np.ndarray:
        """g(x) = M⁻¹(q), eq. (3)."""
        return self.inverse_mass_matrix(q)

    def end_effector_position(self, q) -> np.ndarray:
        """World position (m) of :attr:`ee_frame` at configuration q."""
        pin.framesForwardKinematics(self.model, self.data, self._vec("q", q))
        return self.data.oMf[self._ee_id].translation.copy()

    # ------------------------------------------------------------------ dynamics (batched, unchecked)
    def _ensure_pool(self, threads: int) -> None:
        if self._pool is None or self._pool_threads != threads:
            self._pool = pin.ModelPool(self.model, threads)
            self._pool_threads = threads

    @staticmethod
    def default_threads() -> int:
        """Threads for batched dynamics: ``DSMC_PIN_THREADS`` or all cores (:func:`default_threads`)."""
        return default_threads()

    def _threads(self, threads: int | None) -> int:
        return threads or getattr(self, "_batch_threads", None) or default_threads()

    def _parallel(self, B: int, threads: int | None) -> int:
        """Threads for one OpenMP call on B states (the pool is sized for the request).

        A thread gets at least _MIN_PER_THREAD states: below that, starting and joining
        the threads costs more than it saves (a 2-joint ABA takes about 0.5 µs).
        """
        t = self._threads(threads)
        self._ensure_pool(t)
        return max(1, min(t, B // _MIN_PER_THREAD))

    @contextlib.contextmanager
    def batch_threads(self, threads: int | None):
        """Within the block, batched methods called without ``threads`` use ``threads``.

        The simulator sets this on the plant and the controller arms for the length of
        a run, so that ``simulate_batch(..., threads=1)`` also runs the controllers'
        inverse dynamics on one thread (one process per core, no oversubscription).
        """
        previous = getattr(self, "_batch_threads", None)
        # Resolved once here: default_threads() reads the environment.
        self._batch_threads = threads or previous or default_threads()
        try:
            yield self
        finally:
            self._batch_threads = previous

    def _pinocchio_batch(self, kind: str, Q: np.ndarray, V: np.ndarray, X: np.ndarray, width: int,
                         threads: int | None = None) -> np.ndarray:
        """RNEA (``kind = "rnea"``) or ABA (``"aba"``) of the model for B states, (B, width).

        One dispatch for every batched Pinocchio call of the package (this arm's and the
        floating base's full model): one state directly, a few in a loop, many through the
        OpenMP ``ModelPool``.  ABA runs in the WORLD convention everywhere, the one
        ``abaInParallel`` uses, so a state gives the same numbers in any batch.
        """
        B = Q.shape[0]
        m, d = self.model, self.data
        if kind == "rnea":
            one, parallel = (lambda q, v, x: pin.rnea(m, d, q, v, x)), pin.rneaInParallel
        else:
            one, parallel = (lambda q, v, x: pin.aba(m, d, q, v, x, _WORLD)), pin.abaInParallel
        if B == 1:
            return one(Q[0], V[0], X[0])[None]
        if B >= _PARALLEL_MIN_BATCH:
            t = self._parallel(B, threads)
            # (B, w) C-ordered arrays are (w, B) Fortran-ordered ones: no copies.
            out = np.empty((width, B), order="F")
            parallel(t, self._pool, np.asfortranarray(Q.T), np.asfortranarray(V.T), np.asfortranarray(X.T), out)
            return out.T
        res = np.empty((B, width))
        for i in range(B):
            res[i] = one(Q[i], V[i], X[i])
        return res

    def gravity_free(self) -> tuple:
        """(model, data) of a copy of the model without gravity: RNEA(q, 0, x) = M(q) x.

        The copy is made once per model object: assigning a new ``arm.model`` makes a new
        one, but a body changed in place inside ``arm.model`` after the first use is not
        in it (change a copy of the model and assign it instead)."""
        if getattr(self, "_massless", None) is None or self._massless_of is not self.model:
            m0 = pin.Model(self.model)
            m0.gravity = pin.Motion.Zero()
            self._massless = (m0, m0.createData(), None, 0, np.zeros(self.n))
            self._massless_of = self.model
        return self._massless[0], self._massless[1]   # type: ignore[index]

    def native_handles(self) -> tuple | None:
        """(model, gravity-free model) as :class:`~dsmc_pin.native.Handle` objects, for
        the kernels that call ABA and RNEA through the native bridge; None when the bridge
        is off (``dsmc_pin.native.STATUS``), or for an arm with joint friction or a
        floating base (whose dynamics are more than one ABA or RNEA call).

        One pair per thread: the kernels release the GIL, so two runs of one (cached) arm
        in two threads must not share a ``pinocchio.Data``."""
        from . import native

        if not native.AVAILABLE or not self.friction.is_zero or getattr(self, "floating", False):
            return None
        key = threading.get_ident()
        handles = self._native.get(key)
        gf = self.gravity_free()[0]
        if handles is None or handles[0].of is not self.model or handles[1].of is not gf:   # a new arm.model
            handles = self._native[key] = (native.handle(self.model), native.handle(gf))
        return handles

    def mass_product_batch(self, Q: np.ndarray, X: np.ndarray, threads: int | None = None) -> np.ndarray:
        """M(q) x for B states, (B, n): RNEA(q, 0, x) of a gravity-free copy of the model
        (friction, a function of q̇, is zero at q̇ = 0).  One RNEA, where RNEA(q, 0, x) −
        RNEA(q, 0, 0) on the model itself takes two."""
        self.gravity_free()
        m0, d0, pool, pool_threads, zero = self._massless    # type: ignore[misc]
        B = Q.shape[0]
        if B < _PARALLEL_MIN_BATCH:
            out = np.empty((B, self.n))
            rnea = pin.rnea
            for i in range(B):
                out[i] = rnea(m0, d0, Q[i], zero, X[i])
            return out
        t = self._threads(threads)
        if pool is None or pool_threads != t:
            pool = pin.ModelPool(m0, t)
            self._massless = (m0, d0, pool, t, zero)
        out = np.empty((self.n, B), order="F")
        pin.rneaInParallel(max(1, min(t, B // _MIN_PER_THREAD)), pool, np.asfortranarray(Q.T),
                           np.zeros((self.n, B), order="F"), np.asfortranarray(X.T), out)
        return out.T

    def rnea_batch(self, Q: np.ndarray, V: np.ndarray, A: np.ndarray, threads: int | None = None) -> np.ndarray:
        """τ = M q̈ + h + F for B states at once; inputs and output of shape (B, n)."""
        if Q.shape[0] == 1 and self.friction.is_zero:          # one state: no batch bookkeeping
            return pin.rnea(self.model, self.data, Q[0], V[0], A[0])[None]
        tau = self._pinocchio_batch("rnea", Q, V, A, self.n, threads)
        if not self.friction.is_zero:
            tau = tau + self.friction.torque(V)
        return tau

    def aba_batch(self, Q: np.ndarray, V: np.ndarray, TAU: np.ndarray, threads: int | None = None) -> np.ndarray:
        """q̈ = ABA(q, q̇, τ − F) for B states at once; inputs and output of shape (B, n)."""
        if not self.friction.is_zero:
            TAU = TAU - self.friction.torque(V)
        return self._pinocchio_batch("aba", Q, V, TAU, self.n, threads)

    def minv_batch(self, Q: np.ndarray, X: np.ndarray, threads: int | None = None) -> np.ndarray:
        """M(q)⁻¹ x for B states, shape (B, n): ABA(q, 0, x) − ABA(q, 0, 0) (gravity cancels)."""
        Z = np.zeros_like(Q)
        return self.aba_batch(Q, Z, X, threads) - self.aba_batch(Q, Z, Z, threads)

    def _forward_dynamics_kernel(self, B: int, threads: int | None = None):
        """The simulator's q̈ = fd(Q, V, TAU): :meth:`aba_batch` for B scenarios, and for
        B = 1 the same ABA (and friction) on 1-D arrays of shape (n,), without the
        batch bookkeeping (the single-scenario integrator runs on 1-D arrays)."""
        if B != 1:
            return lambda Q, V, TAU: self.aba_batch(Q, V, TAU, threads)
        aba, m, d, fr = pin.aba, self.model, self.data, self.friction
        if fr.is_zero:
            return lambda q, v, tau: aba(m, d, q, v, tau, _WORLD)
        return lambda q, v, tau: aba(m, d, q, v, tau - fr.torque(v), _WORLD)


#: The arm class of each base (:meth:`Arm.class_for_base`); subclasses add themselves.
_ARM_CLASSES: dict[str, type[Arm]] = {"fixed": Arm}
