"""Reading, validating and perturbing URDF files (with yourdfpy).

Pinocchio's URDF parser accepts files that make no physical sense (a moving link with
negative mass) and reports malformed XML as a bare ``ValueError`` after printing to
stderr.  This module checks a file first, so users get a :class:`ModelError` that names
the file, the link and the rule, and it writes perturbed copies of a URDF (scaled
masses) for model-mismatch studies.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .errors import ModelError, ModelFileError, ParameterError, UnknownNameError

__all__ = ["PAPER_URDF", "paper_urdf_path", "validate_urdf", "write_scaled_urdf"]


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


def _load_yourdfpy(path: Path):
    import yourdfpy  # local import: only needed when a file is checked or rewritten

    return yourdfpy.URDF.load(
        str(path),
        build_scene_graph=False,
        load_meshes=False,
        build_collision_scene_graph=False,
        load_collision_meshes=False,
    )


def validate_urdf(path: str | os.PathLike) -> Path:
    """Check that ``path`` is a readable, well-formed URDF with physical inertias.

    Rules: the file exists; it is well-formed XML with a ``<robot>`` root; every link
    that declares an ``<inertial>`` has a finite mass > 0 and a symmetric positive
    semi-definite inertia that satisfies the triangle inequalities.  Links without an
    ``<inertial>`` or with mass 0 are allowed here (fixed frames such as UR5's
    ``ee_link``, the base); that every *moving* body has a mass > 0 is checked on the
    Pinocchio model (:class:`dsmc_pin.Arm`), after fixed links are merged.

    Returns the resolved path.  Raises :class:`ModelFileError` or :class:`ModelError`.
    """
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"URDF file not found: {str(p)!r}")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as exc:
        raise ModelError(f"URDF file {str(p)!r} is not well-formed XML: {exc}") from None
    if root.tag != "robot":
        raise ModelError(f"URDF file {str(p)!r} has root element <{root.tag}>, expected <robot>")
    try:
        urdf = _load_yourdfpy(p)
    except Exception as exc:  # noqa: BLE001 - yourdfpy raises assorted types for schema problems
        raise ModelError(f"URDF file {str(p)!r} could not be read: {exc}") from None
    for link in urdf.robot.links:
        inertial = link.inertial
        if inertial is None:
            continue
        mass = inertial.mass
        if mass is None or not np.isfinite(mass) or mass < 0:
            raise ModelError(
                f"URDF {p.name}: link {link.name!r} has mass {mass!r}; a link's mass must be finite and >= 0 "
                "(0 only for massless frames fixed to a body with mass)"
            )
        inertia = np.asarray(inertial.inertia if inertial.inertia is not None else np.zeros((3, 3)))
        _check_inertia(p.name, link.name, inertia)
    return p.resolve()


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
    src = validate_urdf(src)
    urdf = _load_yourdfpy(src)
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
