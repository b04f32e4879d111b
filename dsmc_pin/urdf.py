"""Reading, validating and perturbing URDF files.

Pinocchio's URDF parser (urdfdom) accepts files that make no physical sense (a moving link
with negative mass), and it reports a malformed file by printing its reason to stderr and
raising a bare "does not contain a valid URDF model".  :func:`read_urdf` checks a file
first with the standard library's XML parser (no mesh or robot library is imported: it
costs about a millisecond), so that users get a :class:`ModelError` that names the file,
the link and the rule; it also returns what loading needs besides Pinocchio's model: the
joints' ``<mimic>`` tags and the mesh files.  (The parser's own reasons, for what only it
checks, are captured by :mod:`dsmc_pin.arm_loading`.)  :func:`missing_meshes` finds the
mesh files Pinocchio would not find, by Pinocchio's own search rule.
:func:`write_scaled_urdf` writes perturbed copies (scaled masses) with yourdfpy, which is
imported only there.
"""

from __future__ import annotations

import os
import stat
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .errors import ModelError, ModelFileError, ParameterError, UnknownNameError

__all__ = ["PAPER_URDF", "MeshNotFoundWarning", "MeshRef", "Mimic", "MissingMesh", "UrdfFile",
           "check_file", "mesh_search_dirs", "missing_mesh_message", "missing_meshes", "paper_urdf_path", "read_urdf",
           "validate_urdf", "write_scaled_urdf"]


class MeshNotFoundWarning(UserWarning):
    """A URDF names a mesh file that is not where Pinocchio looks: the arm runs (its
    dynamics need no meshes), but a viewer cannot draw that geometry."""


def paper_urdf_path() -> Path:
    """Path of the bundled ``two_link.urdf`` (the paper's arm), read with importlib.resources.

    The file lives in the repository's top-level ``urdf/``, which the package installs as
    the data package ``dsmc_pin.urdf_data`` (``pyproject.toml``: ``package-dir``); an
    editable install maps the same name onto the source folder.  Run from a source
    checkout without installing (``python -c "import dsmc_pin"`` in the repository), the
    package is the source folder and the data package does not exist under it: the file
    is then the checkout's ``urdf/two_link.urdf``.  Pinocchio needs a real file, so a
    package that is not on the file system (a zip) is refused.
    """
    from importlib.resources import files

    try:
        resource = files("dsmc_pin.urdf_data") / "two_link.urdf"
    except ModuleNotFoundError:
        checkout = Path(__file__).resolve().parent.parent / "urdf" / "two_link.urdf"
        if checkout.is_file():
            return checkout
        raise ModelFileError("the bundled URDF data package dsmc_pin.urdf_data is missing "
                             "(installation is incomplete; reinstall dsmc-pin)") from None
    path = Path(str(resource))
    if not path.is_file():
        raise ModelFileError(f"the bundled two_link.urdf was not found at {str(path)!r} "
                             "(installation is incomplete, or installed as a zip)")
    return path


PAPER_URDF = paper_urdf_path()


class MeshRef(NamedTuple):
    """A ``<mesh filename=...>`` of a link: ``kind`` is ``"visual"`` or ``"collision"``,
    ``position`` its place among the link's elements of that kind."""

    link: str
    kind: str
    position: int
    filename: str


class Mimic(NamedTuple):
    """A ``<mimic>`` joint: q_joint = multiplier · q_leader + offset (rad or m)."""

    joint: str
    leader: str
    multiplier: float | str
    offset: float | str


class MissingMesh(NamedTuple):
    """A mesh that is not found, and the paths that were looked for (none for a URI
    scheme Pinocchio does not handle)."""

    mesh: MeshRef
    looked_for: tuple[str, ...]


@dataclass(frozen=True)
class UrdfFile:
    """What :func:`read_urdf` found in a checked URDF file."""

    path: Path                      # resolved
    robot: str                      # the <robot name>
    links: tuple[str, ...]
    mimics: tuple[Mimic, ...]
    meshes: tuple[MeshRef, ...]
    continuous: tuple[str, ...] = ()   # the continuous (unbounded revolute) joints

    @property
    def folder(self) -> Path:
        return self.path.parent


_KINDS = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a named pipe"), (stat.S_ISSOCK, "a socket"))


def check_file(path: str | os.PathLike, what: str = "URDF") -> Path:
    """``path`` if it is a regular file; else a :class:`ModelFileError` that says what it
    is (missing, a directory, a device, a broken link, unreadable) and that a ``what``
    file was expected."""
    p = Path(path)
    expected = f"expected a {what} file"
    try:
        st = p.stat()
    except FileNotFoundError:
        if p.is_symlink():
            raise ModelFileError(f"{what} path {str(p)!r} is a broken symbolic link (to "
                                 f"{os.readlink(p)!r}); {expected}") from None
        raise ModelFileError(f"{what} file not found: {str(p)!r}") from None
    except OSError as exc:          # a name too long, a path through a file, no permission
        raise ModelFileError(f"{what} path {str(p)!r} cannot be opened ({exc.strerror}); {expected}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ModelFileError(f"{what} path {str(p)!r} is a directory; {expected} (e.g. robot.urdf) inside it")
    if not stat.S_ISREG(st.st_mode):
        kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
        raise ModelFileError(f"{what} path {str(p)!r} is {kind}, not a regular file; {expected}")
    return p


def _number(raw: str, file_name: str, where: str) -> float:
    try:
        return float(raw)
    except ValueError:
        raise ModelError(f"URDF {file_name}: {where} is {raw!r}, which is not a number") from None


def read_urdf(path: str | os.PathLike) -> UrdfFile:
    """Check that ``path`` is a readable, well-formed URDF with physical inertias, and
    return its joints' ``<mimic>`` tags and its mesh files.

    Rules: the file exists and is a regular file; it is well-formed XML with a
    ``<robot>`` root; every link that declares an ``<inertial>`` has a finite mass >= 0
    (``<mass value>``, 0 if the value is absent) and a symmetric positive semi-definite
    inertia that satisfies the triangle inequalities (missing ``ixx``/``iyy``/``izz``
    read as 1 and products as 0, yourdfpy's reading; no ``<inertia>`` reads as zero).
    Links without an ``<inertial>`` or with mass 0 are allowed here (fixed frames such as
    UR5's ``ee_link``, the base); that every *moving* body has a mass > 0 is checked on
    the Pinocchio model (:class:`dsmc_pin.Arm`), after fixed links are merged.  The
    tree itself (one root, known parents, joint limits, unique names) is urdfdom's to
    check when Pinocchio builds the model.

    Raises :class:`ModelFileError` or :class:`ModelError`.
    """
    p = check_file(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"URDF file {str(p)!r} cannot be read ({exc.strerror})") from None
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise ModelError(f"URDF file {str(p)!r} is not well-formed XML: {exc}") from None
    if root.tag != "robot":
        raise ModelError(f"URDF file {str(p)!r} has root element <{root.tag}>, expected <robot>")
    links, meshes = [], []
    for link in root.findall("link"):
        name = link.get("name", "")
        links.append(name)
        _check_inertial(p.name, name, link.find("inertial"))
        for kind in ("visual", "collision"):
            for i, element in enumerate(link.findall(kind)):
                mesh = element.find("geometry/mesh")
                if mesh is not None and mesh.get("filename"):
                    meshes.append(MeshRef(name, kind, i, str(mesh.get("filename"))))
    mimics = []
    for joint in root.findall("joint"):
        m = joint.find("mimic")
        if m is not None:
            mimics.append(Mimic(joint.get("name", ""), m.get("joint", ""),
                                _float_or_raw(m.get("multiplier", "1")), _float_or_raw(m.get("offset", "0"))))
    continuous = tuple(j.get("name", "") for j in root.findall("joint") if j.get("type") == "continuous")
    return UrdfFile(p.resolve(), root.get("name", ""), tuple(links), tuple(mimics), tuple(meshes), continuous)


def _float_or_raw(raw: str) -> float | str:
    try:
        return float(raw)
    except ValueError:
        return raw


def _check_inertial(file_name: str, link: str, inertial) -> None:
    if inertial is None:
        return
    mass_el = inertial.find("mass")
    mass = None if mass_el is None else _number(mass_el.get("value", "0"), file_name,
                                                 f"link {link!r}'s <mass value>")
    if mass is None or not np.isfinite(mass) or mass < 0:
        raise ModelError(
            f"URDF {file_name}: link {link!r} has mass {mass!r}; a link's mass must be finite and >= 0 "
            "(0 only for massless frames fixed to a body with mass)"
        )
    el = inertial.find("inertia")
    if el is None:
        inertia = np.zeros((3, 3))
    else:
        def get(key: str, default: str) -> float:
            return _number(el.get(key, default), file_name, f"link {link!r}'s <inertia {key}>")

        ixx, iyy, izz = get("ixx", "1"), get("iyy", "1"), get("izz", "1")
        ixy, ixz, iyz = get("ixy", "0"), get("ixz", "0"), get("iyz", "0")
        inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    _check_inertia(file_name, link, inertia)


def validate_urdf(path: str | os.PathLike) -> Path:
    """Check a URDF file (:func:`read_urdf`'s rules) and return its resolved path."""
    return read_urdf(path).path


# ---------------------------------------------------------------------------- meshes
def _ros_paths() -> list[str]:
    """The folders Pinocchio adds to ``package_dirs`` from the environment (its
    ``rosPaths``): ``ROS_PACKAGE_PATH`` (and the parent of an entry holding a
    ``package.xml``), then ``AMENT_PREFIX_PATH`` entries + ``/share``."""
    out = []
    for entry in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
        if entry:
            out.append(entry)
            if os.path.exists(os.path.join(entry, "package.xml")):
                out.append(os.path.join(entry, ".."))
    out += [entry + "/share" for entry in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if entry]
    return out


def mesh_search_dirs(package_dirs: Sequence[str], urdf: UrdfFile) -> list[str]:
    """The folders given to Pinocchio's geometry parser for ``urdf``: ``package_dirs``,
    then the URDF's own folder (so that a mesh path relative to the file is found, as
    ROS tools and MuJoCo find it; Pinocchio alone would not look there)."""
    folder = str(urdf.folder)
    return [*package_dirs, *([folder] if folder not in package_dirs else [])]


def _candidates(filename: str, dirs: Sequence[str]) -> tuple[str, ...]:
    """The paths Pinocchio tries for a mesh ``filename`` (its ``retrieveResourcePath``):
    ``package://`` (or ``model://``) and relative paths under each folder in turn,
    ``file://`` and absolute paths as written; other URI schemes it refuses."""
    if "://" in filename:
        scheme, rest = filename.split("://", 1)
        if scheme in ("package", "model"):
            return tuple(f"{d}/{rest}" for d in dirs)
        return (rest,) if scheme == "file" else ()
    if os.path.isabs(filename):
        return (filename,)
    return tuple(f"{d}/{filename}" for d in dirs)


def missing_meshes(urdf: UrdfFile, search_dirs: Sequence[str]) -> tuple[MissingMesh, ...]:
    """The meshes of ``urdf`` that Pinocchio would not find in ``search_dirs`` (and the
    folders it adds from the environment)."""
    dirs = [*search_dirs, *_ros_paths()]
    out = []
    for mesh in urdf.meshes:
        tried = _candidates(mesh.filename, dirs)
        # Pinocchio takes the first candidate that exists, file or not.
        first = next((c for c in tried if os.path.exists(c)), None)
        if first is None or not os.path.isfile(first):
            out.append(MissingMesh(mesh, tried))
    return tuple(out)


def missing_mesh_message(urdf: UrdfFile, missing: Sequence[MissingMesh], package_dirs: Sequence[str]) -> str:
    """One message for every missing mesh of a URDF: link, file, where it was looked for."""
    lines = []
    for m in missing:
        where = ("a URI scheme Pinocchio does not read (package://, model://, file:// or a path)"
                 if not m.looked_for else "looked for " + ", ".join(repr(c) for c in m.looked_for))
        lines.append(f"link {m.mesh.link!r} <{m.mesh.kind}> mesh {m.mesh.filename!r} not found ({where})")
    return (f"URDF {urdf.path.name}: " + "; ".join(lines) +
            f". Folders searched: package_dirs {list(package_dirs)}, then the URDF's folder {str(urdf.folder)!r}"
            + (f" and ROS_PACKAGE_PATH/AMENT_PREFIX_PATH {_ros_paths()}" if _ros_paths() else "") +
            ". The arm runs (its dynamics need no meshes); a viewer does not draw these geometries.")


def _check_inertia(file_name: str, link: str, inertia: np.ndarray) -> None:
    if not np.all(np.isfinite(inertia)):
        raise ModelError(f"URDF {file_name}: link {link!r} has a non-finite inertia {inertia.tolist()}")
    eig = np.linalg.eigvalsh(0.5 * (inertia + inertia.T))
    tol = 1e-12 * max(1.0, float(np.abs(eig).max()))
    if eig.min() < -tol:
        raise ModelError(
            f"URDF {file_name}: link {link!r} inertia has a negative principal moment {eig.min():.3g}; "
            "an inertia tensor must be positive semi-definite"
        )
    a, b, c = sorted(eig)
    if a + b < c - tol:
        raise ModelError(
            f"URDF {file_name}: link {link!r} principal moments {eig.tolist()} violate the triangle "
            "inequality (I1 + I2 >= I3) that every rigid body satisfies"
        )


def write_scaled_urdf(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    mass_scale: float | Mapping[str, float],
) -> Path:
    """Write a copy of ``src`` with link masses and inertias multiplied by a factor.

    ``mass_scale`` is one factor for every link with an ``<inertial>``, or a mapping
    ``{link_name: factor}`` (unlisted links keep their values).  Scaling mass and
    inertia together keeps each link's COM and radius of gyration, the usual way to
    model a payload or manufacturing error in model-mismatch studies.
    """
    import yourdfpy  # only here: it writes the copy (and imports trimesh, about 1 s)

    src = validate_urdf(src)
    urdf = yourdfpy.URDF.load(str(src), build_scene_graph=False, load_meshes=False,
                              build_collision_scene_graph=False, load_collision_meshes=False)
    names = [link.name for link in urdf.robot.links]
    if isinstance(mass_scale, Mapping):
        unknown = sorted(set(mass_scale) - set(names))
        if unknown:
            raise UnknownNameError(f"unknown link(s) {unknown} in mass_scale; links of {src.name}: {names}")
        factors = dict(mass_scale)
    else:
        factors = {name: float(mass_scale) for name in names}
    for name, f in factors.items():
        if not (np.isfinite(f) and f > 0):
            raise ParameterError(f"mass scale for link {name!r} must be finite and > 0, got {f!r}")
    for link in urdf.robot.links:
        if link.inertial is None or link.name not in factors:
            continue
        f = factors[link.name]
        link.inertial.mass = link.inertial.mass * f
        if link.inertial.inertia is not None:
            link.inertial.inertia = np.asarray(link.inertial.inertia) * f
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    urdf.write_xml_file(str(dst))
    return dst
