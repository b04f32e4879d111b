"""Loading an arm: where it comes from, and the URDF → Pinocchio model step.

:class:`ArmSource` records how an arm was built (so it pickles, travels to Dask workers
and is stored in results); :func:`load_model` checks a URDF (:func:`dsmc_pin.urdf.read_urdf`)
and builds the Pinocchio model, with Pinocchio's free-flyer root joint for a floating
base, locked joints (:func:`resolve_locked_joints`, the one check of ``locked_joints``),
the ``<mimic>`` rule (:func:`check_mimic_joints`) and the base's inertia
(:func:`set_base_inertia`).  The geometry viewers draw is an :class:`ArmGeometry`, built
on first use.  :func:`example_robot` finds an example-robot-data robot's files and
reference posture without building the package's own robot (which loads every mesh).

The dynamics live in :mod:`dsmc_pin.arm` (fixed base) and :mod:`dsmc_pin.floating`
(free-floating base); :func:`default_threads` is the one rule for the thread count of
batched dynamics.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import tempfile
import threading
import warnings
import xml.etree.ElementTree as ET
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
from .urdf import (
    MeshNotFoundWarning,
    MissingMesh,
    UrdfFile,
    mesh_search_dirs,
    missing_mesh_message,
    missing_meshes,
    read_urdf,
)

__all__ = ["BASE_KINDS", "ArmGeometry", "ArmSource", "ExampleRobot", "LoadedModel", "base_source_fields",
           "build_model", "check_base", "check_mimic_joints", "check_rotational_inertia", "check_scalar_joints",
           "default_threads", "example_robot", "example_robot_names", "gravity_vector", "joint_unit", "load_model",
           "resolve_locked_joints", "root_link_name", "set_base_inertia"]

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


def base_source_fields(base: str, base_mass, base_inertia, base_com) -> dict[str, Any]:
    """The base keys of an :class:`ArmSource` for a builder's base arguments (floats and
    tuples, so that the source pickles, hashes and writes as JSON)."""
    return {
        "base": base,
        "base_mass": None if base_mass is None else float(base_mass),
        "base_inertia": (None if base_inertia is None
                         else _nested_tuple(np.asarray(base_inertia, dtype=float).tolist())),
        "base_com": None if base_com is None else tuple(float(x) for x in np.asarray(base_com, dtype=float)),
    }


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


class ExampleRobot(NamedTuple):
    """An example-robot-data robot's URDF, mesh folders and reference posture
    ``{joint name: value}`` (rad or m), and whether the package gives it a free-flyer."""

    urdf_path: Path
    package_dirs: list[str]
    reference: dict[str, float]
    free_flyer: bool


def example_robot(name: str) -> ExampleRobot:
    """Where example-robot-data keeps robot ``name``, and its reference posture.

    The package's loader builds the robot with every mesh when it is constructed (about
    3 s for a UR5).  For a loader that only sets the class attributes of
    ``RobotLoader`` (every URDF robot but a few), this reads the same files its
    constructor would (``getModelPath``; the SRDF's ``ref_posture``, normalised) on a
    model without geometry; a loader with its own constructor is constructed as before.
    Without an SRDF the posture is empty: a locked joint is then held at 0, the neutral
    value the loader's posture would give it.  An SDF robot is refused.
    """
    from example_robot_data.robots_loader import ROBOTS
    from example_robot_data.utils import RobotLoader, getModelPath

    if name not in ROBOTS:
        raise UnknownNameError(f"unknown example-robot-data robot {name!r}; known robots: {sorted(ROBOTS)}")
    cls = ROBOTS[name]
    free_flyer = bool(getattr(cls, "free_flyer", False))
    if not cls.urdf_filename:
        raise ModelError(f"example-robot-data robot {name!r} is described by an SDF file "
                         f"({cls.sdf_filename!r}); dsmc-pin loads URDF robots")
    if cls.__init__ is RobotLoader.__init__ and not cls.sdf_filename:
        rel = os.path.join(cls.path, cls.urdf_subpath, cls.urdf_filename)
        model_path = cls.model_path or getModelPath(rel)
        urdf_path = Path(os.path.join(model_path, rel))
        reference = {}
        if cls.srdf_filename:
            srdf = os.path.join(model_path, cls.path, cls.srdf_subpath, cls.srdf_filename)
            reference = _srdf_posture(urdf_path, srdf, cls.ref_posture, free_flyer, name)
    else:
        loader = cls()
        model_path, urdf_path = loader.model_path, Path(loader.df_path)
        reference = _reference_posture(loader.robot.model, getattr(loader.robot, "q0", None))
    # Meshes are referenced as package://example-robot-data/robots/...: the package
    # directory is the folder that holds "example-robot-data".
    mp = Path(model_path).resolve()
    return ExampleRobot(urdf_path, [str(mp), str(mp.parent), str(mp.parent.parent)], reference, free_flyer)


def _srdf_posture(urdf_path: Path, srdf: str, posture: str | None, free_flyer: bool, name: str) -> dict[str, float]:
    """The loader's q0 (``readParamsFromSrdf``): the SRDF's reference configuration
    ``posture`` (neutral if None), normalised, as ``{joint name: value}``."""
    model = build_model(urdf_path, floating=free_flyer)
    pin.loadReferenceConfigurations(model, srdf, False)
    q0 = pin.neutral(model)
    if posture is not None:
        if posture not in model.referenceConfigurations:
            raise ModelError(f"example-robot-data robot {name!r}: its SRDF {srdf!r} has no reference posture "
                             f"{posture!r}; it has {sorted(model.referenceConfigurations.keys())}")
        q0 = model.referenceConfigurations[posture].copy()
    return _reference_posture(model, pin.normalize(model, q0))


#: Pinocchio's prismatic joints: q is a length (m).  Every other joint an arm accepts
#: (revolute, continuous, helical) has an angle (rad).
_PRISMATIC = ("JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned")


def joint_unit(joint_model) -> str:
    """``"m"`` for a prismatic joint, ``"rad"`` for the others: the unit of its q (q̇ and
    q̈ per second, and its effort in N or N·m)."""
    return "m" if joint_model.shortname() in _PRISMATIC else "rad"


def check_scalar_joints(model, first: int) -> None:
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


def gravity_vector(gravity) -> np.ndarray | None:
    """``gravity`` (m/s²) as a finite (3,) array, or None for None; errors name its shape."""
    if gravity is None:
        return None
    g = np.asarray(gravity, dtype=float)
    if g.shape != (3,):
        raise DimensionError(f"gravity must be a 3-vector in m/s² (e.g. [0, 0, -9.8]), got shape {g.shape}")
    if not np.all(np.isfinite(g)):
        raise DimensionError(f"gravity must be finite, got {g.tolist()}")
    return g


def check_base(base) -> str:
    """``base`` if it is one of :data:`BASE_KINDS`, else an error that lists them."""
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
def root_link_name(model) -> str:
    """The URDF root link of a free-flyer model: the body frame on joint 1."""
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


def check_rotational_inertia(I: np.ndarray, where: str) -> None:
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
    root = root_link_name(model)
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
        check_rotational_inertia(rot, "(given)")
    else:
        check_rotational_inertia(rot, f"of the root link {root!r} in {file_name} (give base_inertia to replace it)")
    model.inertias[1] = pin.Inertia(mass, lever, rot)


# ---------------------------------------------------------------------------- the parser
_FD2_LOCK = threading.Lock()


@contextlib.contextmanager
def _captured_fd2():
    """What C and C++ code writes to file descriptor 2 inside the block (urdfdom prints its
    reasons there, not into the exception), collected in a temporary file; its text is
    appended to the yielded list when the block ends.  One block at a time (fd 2 is the
    process's).  Without a usable fd 2 the block runs uncaptured."""
    text: list[str] = []
    with _FD2_LOCK, tempfile.TemporaryFile() as tmp:
        saved = None
        try:
            if sys.stderr is not None:
                sys.stderr.flush()
            saved = os.dup(2)
            os.dup2(tmp.fileno(), 2)
        except (OSError, ValueError):
            if saved is not None:
                os.close(saved)
            saved = None
        try:
            yield text
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
            tmp.seek(0)
            text.append(tmp.read().decode("utf-8", "replace"))


def _reemit(text: list[str]) -> None:
    """Give back to stderr what a successful call wrote there (a parser's warnings, or
    another thread's output in that window): only a failure's reasons are kept."""
    if text and text[0] and sys.stderr is not None:
        sys.stderr.write(text[0])
        sys.stderr.flush()


#: urdfdom's follow-up lines, which only say that the line before them failed.
_FOLLOW_UPS = ("joint xml is not initialized correctly", "link xml is not initialized correctly",
               "material xml is not initialized correctly")


def _reasons(text: list[str]) -> str:
    """urdfdom's messages, one phrase each, without its source locations."""
    lines = []
    for line in (text[0] if text else "").splitlines():
        line = line.strip()
        if not line or line.startswith("at line "):
            continue
        for prefix in ("Error:", "Warning:"):
            if line.startswith(prefix):
                line = line[len(prefix):].strip()
        lines.append(line)
    kept = [x for x in lines if x not in _FOLLOW_UPS]
    return "; ".join(kept or lines)


#: The angle limits a continuous joint's revolute twin gets (rad): never reached.
CONTINUOUS_LIMIT = 1e9


def revolute_twin_xml(path: Path) -> str | None:
    """The URDF at ``path`` with every continuous joint made a revolute joint without
    position limits (its "revolute twin"), or None when it has no continuous joint.

    Pinocchio gives a continuous joint the configuration (cos θ, sin θ) (nq = 2, nv = 1);
    the twin has the angle θ itself (nq = nv = 1) and the same kinematics and dynamics at
    every θ (M, h and G are 2π-periodic in it).  The package keeps joint angles as
    angles: the plant integrates θ, and the loop hands a controller the measured angle
    within π of its reference, so its error is an angle difference
    (:class:`~dsmc_pin.sensors.SensorArgs` ``wrap``; the metrics measure the error so too)."""
    import xml.etree.ElementTree as ET

    tree = ET.parse(str(path))
    joints = [j for j in tree.getroot().findall("joint") if j.get("type") == "continuous"]
    if not joints:
        return None
    for j in joints:
        j.set("type", "revolute")
        lim = j.find("limit")
        if lim is None:
            lim = ET.SubElement(j, "limit", {"effort": "0", "velocity": "0"})
        lim.set("lower", f"{-CONTINUOUS_LIMIT:g}")
        lim.set("upper", f"{CONTINUOUS_LIMIT:g}")
    return ET.tostring(tree.getroot(), encoding="unicode")


def build_model(path: Path, floating: bool = False):
    """Pinocchio's model of the URDF at ``path`` (free-flyer root if ``floating``; its
    continuous joints as their revolute twins, :func:`revolute_twin_xml`); a
    :class:`ModelError` that quotes the parser's reasons (two roots, a joint without
    ``<limit>``, a name used twice, ...) when it fails, with nothing left on stderr."""
    model = error = None
    twin = revolute_twin_xml(path)
    with _captured_fd2() as text:
        try:
            if twin is not None:
                model = (pin.buildModelFromXML(twin, pin.JointModelFreeFlyer()) if floating
                         else pin.buildModelFromXML(twin))
            else:
                model = (pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer()) if floating
                         else pin.buildModelFromUrdf(str(path)))
        except Exception as exc:  # noqa: BLE001 - Pinocchio raises ValueError/RuntimeError with C++ text
            error = exc
    if error is not None:
        reasons = _reasons(text)
        if reasons:
            raise ModelError(f"URDF file {str(path)!r} is not a valid URDF: {reasons} "
                             "(Pinocchio's URDF parser)") from None
        raise ModelError(f"Pinocchio could not build a model from {str(path)!r}: {error}") from None
    _reemit(text)
    return model


def check_mimic_joints(urdf: UrdfFile, locked: Sequence[tuple[str, float]]) -> None:
    """Refuse a ``<mimic>`` joint that is not locked, naming it and its leader.

    A mimic joint follows another (q = multiplier · q_leader + offset) with no actuator
    of its own.  Pinocchio 4.1 builds such a joint only with ``mimic=True``, and then its
    ABA, which the plant integrates (and the native bridge, and ``abaInParallel``), refuses
    the model; without that flag the joint is an independent actuated joint, which is
    another robot (a gripper's second finger would get its own controller).  So a mimic
    joint is accepted only locked (``locked_joints``), where it is held at its value while
    its leader stays actuated: usually, lock the leader too (the Panda's two fingers).
    """
    held = {name for name, _ in locked}
    free = [m for m in urdf.mimics if m.joint not in held]
    if not free:
        return
    each = "; ".join(f"joint {m.joint!r} mimics {m.leader!r} (q = {m.multiplier} · q_{m.leader} + {m.offset})"
                     for m in free)
    raise ModelError(
        f"URDF {urdf.path.name}: {each}. dsmc-pin does not couple joints (Pinocchio's ABA, which the plant "
        "integrates, has no mimic joints), and an independent actuated joint would be another robot: lock "
        f"it, locked_joints={[m.joint for m in free]} (usually with its leader)")


# ---------------------------------------------------------------------------- geometry
class ArmGeometry:
    """An arm's visual and collision models (``pinocchio.GeometryModel``), built on first use.

    Viewers need them and the dynamics do not, and building them loads every mesh
    (seconds for a UR5), so loading an arm only records how to build them: the URDF, the
    mesh folders, the base, the locked joints.  Meshes that are missing (``missing``,
    warned about when the arm was loaded) are left out, so the other links are still
    drawn.  A geometry that cannot be built at all leaves both models None and says why
    in :attr:`error`.  Arms copied from one another share it (their kinematics are the
    same).
    """

    def __init__(self, urdf: UrdfFile | None = None, search_dirs: Sequence[str] = (), *, floating: bool = False,
                 locked: Sequence[tuple[str, float]] = (), missing: Sequence[MissingMesh] = (),
                 joint_names: Sequence[str] = (), visual=None, collision=None):
        self._urdf = urdf
        self._joint_names = tuple(joint_names)      # of the unreduced model, to notice an edited file
        self._dirs = list(search_dirs)
        self._floating = floating
        self._locked = list(locked)
        self.missing: tuple[MissingMesh, ...] = tuple(missing)
        self._visual, self._collision = visual, collision
        self._error: str | None = None
        self._pending = urdf is not None
        self._lock = threading.Lock()

    @classmethod
    def given(cls, visual, collision, missing: Sequence[MissingMesh] = ()) -> ArmGeometry:
        """Models already built (or None: nothing to draw)."""
        return cls(visual=visual, collision=collision, missing=missing)

    @property
    def visual(self):
        self._load()
        return self._visual

    @property
    def collision(self):
        self._load()
        return self._collision

    @property
    def error(self) -> str | None:
        """Why the geometry could not be built (``Type: message``), or None."""
        self._load()
        return self._error

    def _load(self) -> None:
        if not self._pending:
            return
        with self._lock:
            if self._pending:
                try:
                    self._visual, self._collision = self._build()
                except Exception as exc:  # noqa: BLE001 - viewers only: the dynamics stand without it
                    self._visual = self._collision = None
                    self._error = f"{type(exc).__name__}: {exc}"
                self._pending = False

    def _build(self) -> tuple:
        assert self._urdf is not None
        path = self._urdf.path
        model = build_model(path, self._floating)
        if self._joint_names and tuple(model.names) != self._joint_names:
            raise ModelError(f"{str(path)!r} changed since the arm was loaded (its joints are now "
                             f"{list(model.names)[1:]}); load the arm again to draw it")
        drop = {(m.mesh.link, m.mesh.kind, m.mesh.position) for m in self.missing}
        with _captured_fd2() as text:
            try:
                if drop:
                    xml = _without(path, drop)
                    models = [pin.buildGeomFromUrdfString(model, xml, kind, package_dirs=self._dirs)
                              for kind in (pin.GeometryType.VISUAL, pin.GeometryType.COLLISION)]
                else:
                    models = [pin.buildGeomFromUrdf(model, str(path), kind, package_dirs=self._dirs)
                              for kind in (pin.GeometryType.VISUAL, pin.GeometryType.COLLISION)]
            except Exception as exc:  # noqa: BLE001 - coal and Pinocchio raise ValueError with C++ text
                reasons = _reasons(text)
                raise type(exc)(f"{exc}{' (' + reasons + ')' if reasons else ''}") from None
        _reemit(text)
        if self._locked:
            ids, q_ref = _locked_ids(model, self._locked)
            _, models = pin.buildReducedModel(model, models, ids, q_ref)
        return models[0], models[1]


def _without(path: Path, drop: set[tuple[str, str, int]]) -> str:
    """The URDF's text without the ``<visual>``/``<collision>`` elements in ``drop``
    ((link, kind, index among the link's elements of that kind))."""
    root = ET.parse(path).getroot()
    for link in root.findall("link"):
        for kind in ("visual", "collision"):
            for i, element in enumerate(link.findall(kind)):
                if (link.get("name", ""), kind, i) in drop:
                    link.remove(element)
    return ET.tostring(root, encoding="unicode")


def _locked_ids(model, locked: Sequence[tuple[str, float]]) -> tuple[list[int], np.ndarray]:
    """Joint ids and the configuration (neutral elsewhere) of the locked joints."""
    q_ref = pin.neutral(model)
    ids = []
    for name, value in locked:
        jid = model.getJointId(name)
        q_ref[model.joints[jid].idx_q] = value
        ids.append(jid)
    return ids, q_ref


# ---------------------------------------------------------------------------- loading
class LoadedModel(NamedTuple):
    """What :func:`load_model` returns: the Pinocchio model, its geometry (built when
    first used), the locked joints and where the URDF and its meshes are."""

    model: Any
    geometry: ArmGeometry
    locked: list[tuple[str, float]]
    path: Path
    package_dirs: list[str]


def _check_package_dirs(package_dirs: Sequence) -> list[str]:
    out = []
    for p in package_dirs:
        path = Path(p).resolve()
        if not path.is_dir():
            if path.exists():
                raise ModelFileError(f"package directory {str(path)!r} is a file; expected a folder that holds "
                                     "the meshes (or their packages)")
            raise ModelFileError(f"package directory not found: {str(path)!r}")
        out.append(str(path))
    return out


def load_model(path, package_dirs: Sequence[str] = (), locked_joints=None,
               reference: Mapping[str, float] | None = None, *, base: str = "fixed",
               base_mass=None, base_inertia=None, base_com=None) -> LoadedModel:
    """Check a URDF, build its Pinocchio model (free-flyer root for a floating base), lock
    joints, and set the base inertia.  Gravity is left to the caller.

    Mesh files that Pinocchio would not find are reported once, here, by a
    :class:`~dsmc_pin.urdf.MeshNotFoundWarning` that names the link, the file, the paths
    looked for and the folders searched; the geometry itself is built when a viewer
    first asks for it (:class:`ArmGeometry`).
    """
    floating = check_base(base) == "free-floating"
    if not floating:
        for key, value in (("base_mass", base_mass), ("base_inertia", base_inertia), ("base_com", base_com)):
            if value is not None:
                raise ParameterError(f"{key} is only used with base = 'free-floating' (this arm has "
                                     f"base = 'fixed'); got {key} = {value!r}")
    urdf = read_urdf(path)
    pkg = _check_package_dirs(package_dirs)
    model = build_model(urdf.path, floating)
    locked = resolve_locked_joints(model, locked_joints, reference)
    check_mimic_joints(urdf, locked)
    dirs = mesh_search_dirs(pkg, urdf)
    missing = missing_meshes(urdf, dirs)
    if missing:
        warnings.warn(missing_mesh_message(urdf, missing, pkg), MeshNotFoundWarning, stacklevel=2)
    geometry = ArmGeometry(urdf, dirs, floating=floating, locked=locked, missing=missing,
                           joint_names=tuple(model.names))
    if locked:
        model = pin.buildReducedModel(model, *_locked_ids(model, locked))
    if floating:
        set_base_inertia(model, base_mass, base_inertia, base_com, urdf.path.name)
    return LoadedModel(model, geometry, locked, urdf.path, pkg)
