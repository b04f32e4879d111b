"""Meshcat scene objects for an :class:`~dsmc_pin.arm.Arm`: its URDF visuals, lines, labels, camera.

The arm is drawn as one meshcat group per Pinocchio joint, placed at the joint
frame ``oMi``; each visual geometry object sits under the group of its parent
joint at its fixed placement ``jMg``.  Animating an arm is then one pose per
joint and frame (not one per geometry object), and the extra copies the replay
needs (the faulted link in red, the translucent "ghost" of the reference) share
the joint groups or mirror them.

Geometry conversion follows Pinocchio's ``MeshcatVisualizer``: primitives through
its ``loadPrimitive``; meshes from the triangles Pinocchio already loaded (coal
BVH models, scaled as in the URDF), sent to meshcat as binary triangle buffers.
That is ~4× smaller than the Collada text meshcat would otherwise embed (UR5:
1.7 MB instead of 6.7 MB per copy) and lets every copy take any colour.  Without
coal, mesh files (.stl, .obj, .dae) are sent as files.

Only the replay and HTML modules use this module; it imports meshcat at import time.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

try:
    import meshcat.geometry as mg
except ImportError as exc:  # pragma: no cover - meshcat is a dependency
    raise ImportError(f"dsmc_pin.viz needs meshcat ({exc}); pip install meshcat") from None

__all__ = ["MeshcatArm", "Rgba", "TextSprite", "node_name", "rgba_to_int", "set_view", "set_background"]

Rgba = tuple[float, float, float, float]


def rgba_to_int(rgba) -> int:
    """0xRRGGBB from an (r, g, b[, a]) colour with components in [0, 1]."""
    r, g, b = (int(round(255 * float(np.clip(c, 0.0, 1.0)))) for c in rgba[:3])
    return (r << 16) | (g << 8) | b


def material(rgba, *, kind: str = "phong") -> mg.Material:
    """A meshcat material of colour ``rgba``; translucent (no depth writes) if alpha < 1."""
    alpha = float(rgba[3]) if len(rgba) > 3 else 1.0
    cls = {"phong": mg.MeshPhongMaterial, "basic": mg.MeshBasicMaterial, "line": mg.LineBasicMaterial}[kind]
    extra = {"depthWrite": False} if alpha < 1.0 else {}
    return cls(color=rgba_to_int(rgba), opacity=alpha, transparent=alpha < 1.0, **extra)


_SAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


def node_name(name: str) -> str:
    """A meshcat path element for ``name`` (no '/', which separates path elements)."""
    return _SAFE.sub("_", str(name)) or "_"


# ----------------------------------------------------------------------------- geometry
_BVH_CACHE: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def _bvh_arrays(key: str, geometry) -> tuple[np.ndarray, np.ndarray]:
    # Keyed by mesh path + scale + size so that arms rebuilt from the same URDF (every
    # Arm.from_source) reuse the arrays: reading triangles one by one is slow (~1 s for a UR5).
    if key not in _BVH_CACHE:
        if len(_BVH_CACHE) > 256:
            _BVH_CACHE.clear()
        verts = np.asarray(geometry.vertices(), dtype=np.float32)
        faces = np.empty((geometry.num_tris, 3), dtype=np.uint32)
        for k in range(geometry.num_tris):
            tri = geometry.tri_indices(k)
            faces[k] = (tri[0], tri[1], tri[2])
        _BVH_CACHE[key] = (verts, faces)
    return _BVH_CACHE[key]


def _mesh_from_file(go):
    suffix = Path(go.meshPath).suffix.lower()
    if suffix == ".stl":
        return mg.StlMeshGeometry.from_file(go.meshPath)
    if suffix == ".obj":
        return mg.ObjMeshGeometry.from_file(go.meshPath)
    if suffix == ".dae":
        return mg.DaeMeshGeometry.from_file(go.meshPath)
    return None


def geometry_of(go) -> tuple[mg.Geometry | None, np.ndarray]:
    """(meshcat geometry, 4×4 scaling to append to the placement) of a Pinocchio GeometryObject.

    Returns ``(None, I)`` for a geometry meshcat cannot show (with no error: a viewer
    should show what it can).
    """
    from pinocchio.visualize import meshcat_visualizer as pmv

    geom = go.geometry
    scale = np.eye(4)
    try:
        import coal
    except ImportError:  # pragma: no cover - Pinocchio wheels ship coal
        coal = None
    if coal is not None and isinstance(geom, coal.ShapeBase):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obj = pmv.loadPrimitive(go)
        if isinstance(obj, mg.Geometry):
            return obj, scale
        return None, scale
    if coal is not None and isinstance(geom, coal.BVHModelBase) and geom.num_tris > 0:
        # coal's loader already applied the URDF <mesh scale>.
        key = f"{go.meshPath}|{tuple(np.round(go.meshScale, 12))}|{geom.num_vertices}|{geom.num_tris}"
        verts, faces = _bvh_arrays(key, geom)
        return mg.TriangularMeshGeometry(verts, faces), scale
    if go.meshPath and Path(go.meshPath).is_file():
        obj = _mesh_from_file(go)
        if obj is not None:
            scale = np.diag([*np.asarray(go.meshScale, dtype=float), 1.0])
        return obj, scale
    return None, scale


def _stick_geometry(model) -> list[tuple[int, str, mg.Geometry, np.ndarray, Rgba]]:
    """Cylinders between successive joints and a sphere per joint: the arm when its URDF
    has no usable visuals (meshes not found)."""
    out = []
    lengths = [np.linalg.norm(model.jointPlacements[j].translation) for j in range(1, model.njoints)]
    r = 0.03 * max(max(lengths, default=0.0), 0.3)
    for j in range(1, model.njoints):
        out.append((j, f"joint_{j}", mg.Sphere(1.6 * r), np.eye(4), (0.35, 0.35, 0.38, 1.0)))
        children = [c for c in range(j + 1, model.njoints) if model.parents[c] == j]
        for c in children:
            p = np.array(model.jointPlacements[c].translation)
            length = float(np.linalg.norm(p))
            if length < 1e-9:
                continue
            # meshcat cylinders lie along their local y axis: rotate y onto p.
            R = pin.Quaternion.FromTwoVectors(np.array([0.0, 1.0, 0.0]), p / length).toRotationMatrix()
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = p / 2
            out.append((j, f"link_{j}_{c}", mg.Cylinder(length, r), T, (0.2, 0.45, 0.8, 1.0)))
    return out


@dataclass
class _Visual:
    joint: int                  # Pinocchio joint id (0: the fixed base)
    name: str
    geometry: mg.Geometry
    placement: np.ndarray       # 4×4 joint-frame placement of the geometry, scaling included
    rgba: Rgba


class MeshcatArm:
    """An arm's visuals converted once, drawable any number of times into meshcat nodes.

    ``joint_paths[j]`` is the node name of Pinocchio joint j's group; draw with
    :meth:`draw` and pose with :meth:`joint_poses`.  ``undrawn`` lists what could not be
    drawn, ``{"link": name, "reason": why}`` per URDF visual: its mesh file was not
    found (:attr:`Arm.missing_meshes <dsmc_pin.arm.Arm.missing_meshes>`), or meshcat
    cannot show its geometry, or the arm has no visual model at all (then every link is
    listed and the arm is drawn as a stick figure).
    """

    def __init__(self, arm):
        self.arm = arm
        self.model = arm.model
        self.data = arm.model.createData()  # our own: never touch arm.data
        self.visuals: list[_Visual] = []
        self.stick_figure = False
        self.undrawn: list[dict[str, str]] = [
            {"link": m.mesh.link, "reason": f"mesh {m.mesh.filename!r} not found"}
            for m in getattr(arm, "missing_meshes", ()) if m.mesh.kind == "visual"]
        vm = arm.visual_model
        if vm is not None:
            for go in vm.geometryObjects:
                geom, scale = geometry_of(go)
                if geom is None:
                    self.undrawn.append({"link": self.model.frames[go.parentFrame].name,
                                         "reason": f"meshcat cannot show its {type(go.geometry).__name__} "
                                                   f"{go.meshPath!r}"})
                    continue
                T = go.placement.homogeneous @ scale
                r, g, b, a = (float(c) for c in go.meshColor)
                self.visuals.append(_Visual(int(go.parentJoint), node_name(go.name), geom, T, (r, g, b, a)))
        if not self.visuals:
            # No geometry (see arm.geometry_error): a stick figure.
            self.stick_figure = True
            why = getattr(arm, "geometry_error", None) or "the arm has no visual geometry"
            self.undrawn = [{"link": f.name, "reason": f"{why}; drawn as a stick figure"}
                            for f in self.model.frames if f.type == pin.FrameType.BODY]
            for j, name, geom, T, rgba in _stick_geometry(self.model):
                self.visuals.append(_Visual(j, node_name(name), geom, T, rgba))
        self.joint_paths = {j: f"j{j}_{node_name(self.model.names[j])}" for j in range(self.model.njoints)}

    def visuals_of(self, joint: int) -> list[_Visual]:
        return [v for v in self.visuals if v.joint == joint]

    def draw(self, node, *, rgba: Rgba | None = None, joints=None, sub: str = "",
             opacity: float | None = None) -> None:
        """Add the visuals of ``joints`` (default all) under ``node/<joint group>/<sub>/``.

        ``rgba`` overrides the URDF colours; ``opacity`` only the alpha.
        """
        for v in self.visuals:
            if joints is not None and v.joint not in joints:
                continue
            color = tuple(rgba) if rgba is not None else v.rgba
            if opacity is not None:
                color = (*color[:3], opacity)
            path = self.joint_paths[v.joint] + (f"/{sub}" if sub else "") + f"/{v.name}"
            leaf = node[path]
            leaf.set_object(mg.Mesh(v.geometry, material(color)))
            leaf.set_transform(v.placement)

    def joint_poses(self, Q: np.ndarray) -> np.ndarray:
        """World placements oMi of joints 1..njoints-1 for each row of Q: (K, njoints-1, 4, 4)."""
        Q = np.asarray(Q, dtype=float)
        out = np.empty((Q.shape[0], self.model.njoints - 1, 4, 4))
        for k, q in enumerate(Q):
            pin.forwardKinematics(self.model, self.data, q)
            for j in range(1, self.model.njoints):
                out[k, j - 1] = self.data.oMi[j].homogeneous
        return out

    def ee_positions(self, Q: np.ndarray) -> np.ndarray:
        """World position (m) of the arm's end-effector frame for each row of Q: (K, 3)."""
        fid = self.model.getFrameId(self.arm.ee_frame)
        out = np.empty((len(Q), 3))
        for k, q in enumerate(np.asarray(Q, dtype=float)):
            pin.forwardKinematics(self.model, self.data, q)
            out[k] = pin.updateFramePlacement(self.model, self.data, fid).translation
        return out


# ----------------------------------------------------------------------------- text
class TextSprite(mg.Object):
    """A camera-facing label: a three.js Sprite textured with meshcat's ``_text`` canvas.

    The canvas is 256 × 256 px with the text centred (black, shrunk to fit the
    width); ``size`` is the sprite's edge in metres.
    """

    _type = "Sprite"

    def __init__(self, text: str, size: float = 1.0, font_size: int = 44, font_face: str = "sans-serif"):
        super().__init__(mg.Box([1, 1, 1]))  # geometry unused: sprites carry their own quad
        self.text = str(text)
        self.size = float(size)
        self.font_size = int(font_size)
        self.font_face = font_face
        self.texture_uuid = mg.GenericTexture({}).uuid
        self.material_uuid = mg.MeshBasicMaterial().uuid

    def lower(self):
        s = self.size
        return {
            "metadata": {"version": 4.5, "type": "Object"},
            "geometries": [],
            "textures": [{"uuid": self.texture_uuid, "type": "_text", "text": self.text,
                          "font_size": self.font_size, "font_face": self.font_face}],
            "materials": [{"uuid": self.material_uuid, "type": "SpriteMaterial", "map": self.texture_uuid,
                           "transparent": True, "depthTest": False, "color": 0xFFFFFF}],
            "object": {"uuid": self.uuid, "type": "Sprite", "material": self.material_uuid,
                       "matrix": [s, 0, 0, 0, 0, s, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], "renderOrder": 10},
        }


# ----------------------------------------------------------------------------- view
def set_background(vis) -> None:
    """Hide meshcat's gradient background: the (transparent) canvas then shows its page.

    meshcat 0.3.2 builds the gradient as a 1×2 RGB texture whose rows are not
    4-byte aligned, which some WebGL implementations (SwiftShader, used by headless
    browsers) draw as garbage.  The HTML export paints its own gradient behind the
    canvas; meshcat's live page is white.
    """
    vis["/Background"].set_property("visible", False)


def set_view(vis, target, eye) -> None:
    """Look at ``target`` from ``eye`` (world coordinates, m, z up).

    meshcat 0.3.2's orbit controls always look at the world origin (three.js
    ``lookAt`` of the controls' target, which meshcat cannot set), so the *scene* is
    moved instead: every node listed by the caller is shifted by −target, and so are
    meshcat's grid and axes, so the view is as if the camera looked at ``target``.
    This function places the camera and the grid and axes; the caller shifts its own
    root nodes by −target.  meshcat's camera sits in a frame rotated by +90° about x
    (three.js is y-up): world (x, y, z) is (x, z, −y) there.
    """
    target = np.asarray(target, dtype=float)
    d = np.asarray(eye, dtype=float) - target
    T = np.eye(4)
    T[:3, 3] = -target
    for node in ("/Grid", "/Axes"):
        vis[node].set_transform(T)
    vis["/Cameras/default/rotated/<object>"].set_property("position", [float(d[0]), float(d[2]), float(-d[1])])
