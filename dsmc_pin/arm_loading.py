"""Loading an arm: where it comes from, and the URDF → Pinocchio model step.

:class:`ArmSource` records how an arm was built (so it pickles, travels to Dask workers
and is stored in results); :func:`load_model` checks a URDF and builds the Pinocchio
model, with Pinocchio's free-flyer root joint for a floating base, locked joints
(:func:`resolve_locked_joints`, the one check of ``locked_joints``) and the base's
inertia (:func:`set_base_inertia`).  The dynamics live in :mod:`dsmc_pin.arm` (fixed
base) and :mod:`dsmc_pin.floating` (free-floating base); :func:`default_threads` is the
one rule for the thread count of batched dynamics.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from .errors import (
    DimensionError,
    ModelError,
    ModelFileError,
    ParameterError,
    UnknownNameError,
)
from .urdf import validate_urdf

__all__ = ["BASE_KINDS", "ArmSource", "LoadedModel", "default_threads", "example_robot_names", "load_model",
           "resolve_locked_joints", "set_base_inertia"]

#: Values of ``base``: an arm bolted to the world, or mounted on a free-flying base.
BASE_KINDS = ("fixed", "free-floating")

@dataclass(frozen=True)
class ArmSource:
    """How to rebuild an arm: enough to pickle it, store it in a result, or ship it.

    ``kind`` is ``"paper"``, ``"urdf"`` or ``"example-robot-data"``; ``name`` the URDF
    path or the robot name; ``locked_joints`` the locked joint names with their
    values (rad or m; ``None`` = the robot's reference posture, or 0 for a plain URDF);
    ``gravity`` the world gravity (m/s²); ``mass_scale`` per-body factors applied after
    loading (model-mismatch studies); ``friction`` the viscous and Coulomb
    coefficients; ``ee_frame`` the end-effector frame if one was chosen.

    ``base`` is ``"fixed"`` or ``"free-floating"``; for a floating base, ``base_mass``
    (kg), ``base_inertia`` (kg·m², 3×3 about the base's COM in the root link's axes, or
    its 3 diagonal entries) and ``base_com`` (m, in the root link frame) replace the
    URDF root body's values when given.  ``to_dict`` writes the four base keys only for
    a floating base, so a fixed arm's dictionary (and every key hashed from it) is the
    same as before they existed.
    """

    kind: str
    name: str = ""
    package_dirs: tuple[str, ...] = ()
    locked_joints: tuple[tuple[str, float | None], ...] = ()
    gravity: tuple[float, ...] | None = None
    mass_scale: tuple[float, ...] | None = None
    friction: tuple[tuple[float, ...], tuple[float, ...], float] | None = None
    ee_frame: str | None = None
    base: str = "fixed"
    base_mass: float | None = None
    base_inertia: tuple[tuple[float, ...], ...] | tuple[float, ...] | None = None
    base_com: tuple[float, ...] | None = None

    def to_dict(self) -> dict:
        d: dict[str, Any] = {
            "kind": self.kind,
            "name": self.name,
            "package_dirs": list(self.package_dirs),
            "locked_joints": {k: v for k, v in self.locked_joints},
            "gravity": None if self.gravity is None else list(self.gravity),
            "mass_scale": None if self.mass_scale is None else list(self.mass_scale),
            "friction": (None if self.friction is None
                         else [list(self.friction[0]), list(self.friction[1]), self.friction[2]]),
            "ee_frame": self.ee_frame,
        }
        if self.base != "fixed" or self.base_mass is not None or self.base_inertia is not None \
                or self.base_com is not None:
            d["base"] = self.base
            d["base_mass"] = self.base_mass
            d["base_inertia"] = None if self.base_inertia is None else _nested_list(self.base_inertia)
            d["base_com"] = None if self.base_com is None else list(self.base_com)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> ArmSource:
        fr = d.get("friction")
        bi = d.get("base_inertia")
        return cls(
            kind=d["kind"],
            name=d.get("name", ""),
            package_dirs=tuple(d.get("package_dirs", ())),
            # A value of None means "at the reference posture" (the list form of
            # locked_joints in scenario files); it is resolved when the arm is built.
            locked_joints=tuple((str(k), None if v is None else float(v))
                                for k, v in dict(d.get("locked_joints") or {}).items()),
            gravity=None if d.get("gravity") is None else tuple(float(x) for x in d["gravity"]),
            mass_scale=None if d.get("mass_scale") is None else tuple(float(x) for x in d["mass_scale"]),
            friction=None if fr is None else (tuple(fr[0]), tuple(fr[1]), float(fr[2])),
            ee_frame=d.get("ee_frame"),
            base=d.get("base", "fixed"),
            base_mass=None if d.get("base_mass") is None else float(d["base_mass"]),
            base_inertia=None if bi is None else _nested_tuple(bi),
            base_com=None if d.get("base_com") is None else tuple(float(x) for x in d["base_com"]),
        )

    def with_changes(self, **changes) -> ArmSource:
        """A copy with some fields replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


def _nested_list(x):
    return [_nested_list(e) for e in x] if isinstance(x, (tuple, list)) else float(x)


def _nested_tuple(x):
    try:
        return tuple(_nested_tuple(e) for e in x)
    except TypeError:
        return float(x)


def default_threads(default: int | None = None) -> int:
    """Threads for batched dynamics: the environment variable ``DSMC_PIN_THREADS``, if set.

    Otherwise ``default``, or all cores (``os.cpu_count()``) when ``default`` is None:
    a single run uses every core by default, while the campaign runner, which runs one
    scenario per core, passes ``default=1``.  Raises :class:`ParameterError` when the
    variable is not a whole number >= 1.
    """
    env = os.environ.get("DSMC_PIN_THREADS", "").strip()
    if env:
        try:
            value = int(env)
        except ValueError:
            value = 0
        if value < 1:
            raise ParameterError(f"DSMC_PIN_THREADS must be a whole number >= 1, got {env!r}")
        return value
    if default is not None:
        return max(1, int(default))
    return max(1, os.cpu_count() or 1)


def example_robot_names() -> list[str]:
    """Names accepted by :meth:`Arm.from_example_robot_data`."""
    from example_robot_data.robots_loader import ROBOTS

    return sorted(ROBOTS)


def _check_scalar_joints(model, first: int) -> None:
    """Joints ``first``.. must be scalar and move bodies with mass (the controllers' rule)."""
    m = model
    if m.njoints <= first:
        raise ModelError("the model has no joints to control")
    bad = []
    for j in range(first, m.njoints):
        jm = m.joints[j]
        kind = jm.shortname()
        # The controllers treat q and q̇ as vectors of one size: one real number
        # per joint.  That excludes continuous (cos, sin), spherical, planar,
        # free-flyer and composite joints.
        if jm.nq != 1 or jm.nv != 1:
            bad.append(f"{m.names[j]} ({kind}, nq={jm.nq}, nv={jm.nv})")
    if bad:
        raise ModelError(
            "joints the controllers cannot handle: " + ", ".join(bad) +
            ". Controllers need scalar joints (revolute or prismatic, nq = nv = 1): "
            "continuous joints use a (cos, sin) configuration and floating or spherical "
            "joints are not actuated arms. Lock them (locked_joints=...) or use a "
            "URDF with limited revolute joints."
        )
    for j in range(first, m.njoints):
        mass = m.inertias[j].mass
        if not np.isfinite(mass) or mass <= 0:
            raise ModelError(
                f"the body moved by joint {m.names[j]!r} has mass {mass!r} (a link without "
                "<inertial>?); every moving body needs a mass > 0"
            )


def _gravity_vector(gravity) -> np.ndarray | None:
    if gravity is None:
        return None
    g = np.asarray(gravity, dtype=float)
    if g.shape != (3,):
        raise DimensionError(f"gravity must be a 3-vector in m/s² (e.g. [0, 0, -9.8]), got shape {g.shape}")
    if not np.all(np.isfinite(g)):
        raise DimensionError(f"gravity must be finite, got {g.tolist()}")
    return g


def _check_base(base) -> str:
    if base not in BASE_KINDS:
        raise UnknownNameError(f"unknown base {base!r}; valid values of base: {list(BASE_KINDS)}")
    return str(base)


def _reference_posture(model, q0) -> dict[str, float]:
    """{joint name: value} of a robot's reference configuration q0 (scalar joints only)."""
    if q0 is None:
        return {}
    q0 = np.asarray(q0, dtype=float)
    out = {}
    for j in range(1, model.njoints):
        jm = model.joints[j]
        if jm.nq == 1 and jm.idx_q < q0.shape[0]:
            out[model.names[j]] = float(q0[jm.idx_q])
    return out


def resolve_locked_joints(model, locked, reference: Mapping[str, float] | None = None
                          ) -> list[tuple[str, float]]:
    """The one check of ``locked_joints``: ``[(name, value), ...]`` for ``model``.

    ``locked`` is None, a sequence of joint names, or a mapping ``{name: value}`` in
    rad (or m).  A name given without a value, or with None, is locked at
    ``reference[name]`` (an example-robot-data robot's reference posture) or else at
    the joint's neutral value, 0.  Only scalar joints (nq = nv = 1) can be locked; a
    floating base's ``root_joint`` cannot.
    """
    if not locked:
        return []
    if isinstance(locked, str):
        locked = [locked]
    items = list(locked.items()) if isinstance(locked, Mapping) else [(name, None) for name in locked]
    valid = [model.names[j] for j in range(1, model.njoints)]
    reference = reference or {}
    out = []
    for name, value in items:
        if not isinstance(name, str) or name not in valid:
            raise UnknownNameError(f"cannot lock unknown joint {name!r}; joints of this model: {valid}")
        if value is None:
            value = reference.get(name, 0.0)
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ModelError(f"locked joint {name!r} value must be a finite number (rad or m) or None "
                             f"(reference posture), got {value!r}") from None
        if not np.isfinite(value):
            raise ModelError(f"locked joint {name!r} value must be finite, got {value!r}")
        jm = model.joints[model.getJointId(name)]
        if jm.nq != 1:
            raise ModelError(f"joint {name!r} has nq={jm.nq}; only scalar joints can be locked at a value")
        out.append((name, value))
    return out


# ---------------------------------------------------------------------------- the base
def _root_link_name(model) -> str:
    for f in model.frames:
        if f.parentJoint == 1 and f.type == pin.FrameType.BODY:
            return f.name
    return model.names[1]


def _inertia_matrix(value) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"base_inertia must be 3 numbers (the diagonal) or a 3×3 matrix in kg·m², "
                             f"got {value!r}") from None
    if a.shape == (3,):
        a = np.diag(a)
    if a.shape != (3, 3):
        raise ParameterError(f"base_inertia must be 3 numbers (the diagonal) or a 3×3 matrix in kg·m², "
                             f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"base_inertia must be finite, got {a.tolist()}")
    if not np.allclose(a, a.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(a).max()))):
        raise ParameterError(f"base_inertia must be symmetric, got {a.tolist()}")
    return 0.5 * (a + a.T)


def _check_rotational_inertia(I: np.ndarray, where: str) -> None:
    eig = np.linalg.eigvalsh(I)
    scale = max(1.0, float(np.abs(eig).max()))
    if eig.min() <= 1e-12 * scale:
        raise ParameterError(
            f"base_inertia {where} is not positive definite (principal moments {eig.tolist()} kg·m²); "
            "a floating base needs three principal moments > 0")
    a, b, c = np.sort(eig)
    if a + b < c * (1 - 1e-12):
        raise ParameterError(
            f"base_inertia {where} has principal moments {eig.tolist()} kg·m² that violate the triangle "
            "inequality (I1 + I2 >= I3) that every rigid body satisfies")


def set_base_inertia(model, base_mass, base_inertia, base_com, file_name: str = "the URDF") -> None:
    """Give the free-flyer body of ``model`` (joint 1) its mass, COM and inertia, in place.

    The base body is the URDF's root link together with every link fixed to it (Pinocchio
    merges them).  Each of ``base_mass`` (kg), ``base_inertia`` (kg·m², about the COM, 3×3
    or its diagonal) and ``base_com`` (m, root link frame) that is given replaces that part
    of the base body's inertia; the others are the URDF's.  Raises
    :class:`~dsmc_pin.errors.ParameterError` for a bad given value and
    :class:`~dsmc_pin.errors.ModelError` when the URDF's root has no mass and no
    ``base_mass`` is given; both name the key.
    """
    root = _root_link_name(model)
    current = model.inertias[1]
    mass, lever, rot = float(current.mass), np.array(current.lever), np.array(current.inertia)
    if base_mass is not None:
        try:
            mass = float(base_mass)
        except (TypeError, ValueError):
            raise ParameterError(f"base_mass must be a number in kg, got {base_mass!r}") from None
        if not (np.isfinite(mass) and mass > 0):
            raise ParameterError(f"base_mass must be finite and > 0 (kg), got {base_mass!r}")
    elif not (np.isfinite(mass) and mass > 0):
        raise ModelError(
            f"{file_name}: the root link {root!r} of this floating-base arm has no inertia (mass {mass!r}); "
            "give base_mass (kg) and base_inertia (kg·m²), or add an <inertial> to the root link")
    if base_com is not None:
        try:
            lever = np.asarray(base_com, dtype=float)
        except (TypeError, ValueError):
            raise ParameterError(f"base_com must be 3 numbers in m, got {base_com!r}") from None
        if lever.shape != (3,) or not np.all(np.isfinite(lever)):
            raise ParameterError(f"base_com must be 3 finite numbers in m (root link frame), got {base_com!r}")
    if base_inertia is not None:
        rot = _inertia_matrix(base_inertia)
        _check_rotational_inertia(rot, "(given)")
    else:
        _check_rotational_inertia(rot, f"of the root link {root!r} in {file_name} (give base_inertia to replace it)")
    model.inertias[1] = pin.Inertia(mass, lever, rot)


class LoadedModel(NamedTuple):
    """What :func:`load_model` returns: the Pinocchio model and its geometry."""

    model: Any
    visual: Any
    collision: Any
    geometry_error: str | None
    locked: list[tuple[str, float]]
    path: Path
    package_dirs: list[str]


def load_model(path, package_dirs: Sequence[str] = (), locked_joints=None,
               reference: Mapping[str, float] | None = None, *, base: str = "fixed",
               base_mass=None, base_inertia=None, base_com=None) -> LoadedModel:
    """Check a URDF, build its Pinocchio model (free-flyer root for a floating base) and
    geometry, lock joints, and set the base inertia.  Gravity is left to the caller."""
    floating = _check_base(base) == "free-floating"
    if not floating:
        for key, value in (("base_mass", base_mass), ("base_inertia", base_inertia), ("base_com", base_com)):
            if value is not None:
                raise ParameterError(f"{key} is only used with base = 'free-floating' (this arm has "
                                     f"base = 'fixed'); got {key} = {value!r}")
    path = validate_urdf(path)
    pkg = [str(Path(p).resolve()) for p in package_dirs]
    for p in pkg:
        if not Path(p).is_dir():
            raise ModelFileError(f"package directory not found: {p!r}")
    try:
        if floating:
            model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
        else:
            model = pin.buildModelFromUrdf(str(path))
    except Exception as exc:  # noqa: BLE001 - Pinocchio raises ValueError/RuntimeError with C++ text
        raise ModelError(f"Pinocchio could not build a model from {str(path)!r}: {exc}") from None
    visual = collision = None
    geometry_error = None
    try:
        visual = pin.buildGeomFromUrdf(model, str(path), pin.GeometryType.VISUAL, package_dirs=pkg)
        collision = pin.buildGeomFromUrdf(model, str(path), pin.GeometryType.COLLISION, package_dirs=pkg)
    except Exception as exc:  # noqa: BLE001 - see below
        # Geometry is only for viewers; a URDF whose meshes cannot be found still
        # has valid dynamics.  Viewers report `geometry_error` themselves.
        visual = collision = None
        geometry_error = f"{type(exc).__name__}: {exc}"
    locked = resolve_locked_joints(model, locked_joints, reference)
    if locked:
        q_ref = pin.neutral(model)
        ids = []
        for jname, value in locked:
            jid = model.getJointId(jname)
            q_ref[model.joints[jid].idx_q] = value
            ids.append(jid)
        if visual is not None:
            model, (visual, collision) = pin.buildReducedModel(model, [visual, collision], ids, q_ref)
        else:
            model = pin.buildReducedModel(model, ids, q_ref)
    if floating:
        set_base_inertia(model, base_mass, base_inertia, base_com, path.name)
    return LoadedModel(model, visual, collision, geometry_error, locked, path, pkg)
