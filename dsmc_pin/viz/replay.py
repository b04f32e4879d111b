"""Replay a finished :class:`~dsmc_pin.results.SimulationResult` as a meshcat animation.

Simulate first, look afterwards: nothing here runs during a simulation.  A replay
is one meshcat animation (``set_animation``) whose clock is simulated time, so
meshcat's own animation controls (play, pause, time slider, speed) scrub it.

What one replay draws, under ``/<prefix>`` (a group placed at ``offset``):

``robot/<joint>/normal/...``   the arm from its URDF visuals, at the recorded q(t);
``robot/<joint>/fault/...``    a red copy of the link that joint moves, shown (and the
                               normal one hidden) while a fault on that actuator is active;
``ghost/<joint>/...``          a translucent copy at the reference q_d(t);
``trace/desired``              the desired end-effector path (green line);
``trace/actual/cNNN``          the actual end-effector path (orange), revealed in chunks
                               as time passes;
``ee/actual``, ``ee/desired``  spheres on the two end-effector positions;
``labels/title``               a label (controller, arm);
``labels/faultN``              a label per fault, shown while that fault is active.

Frames are decimated to ``fps`` per simulated second (nearest recorded sample);
fault switches are placed at their exact recorded times, not at frame times.

:func:`replay_live` streams replays to a meshcat server; several calls on one
viewer (distinct prefixes) accumulate into one animation, side by side.
"""

from __future__ import annotations

import os
import weakref
from dataclasses import dataclass, field

import meshcat.geometry as mg
import numpy as np
from meshcat.animation import Animation, AnimationClip, AnimationTrack

from ..errors import DimensionError, ParameterError, ResultFileError
from ..results import SimulationResult, load_result
from .scene import MeshcatArm, TextSprite, material, node_name, set_background, set_view

__all__ = ["Replay", "FaultTrack", "fault_text", "build_replay", "check_result_for_arm", "resolve_result",
           "resolve_arm", "frame_indices", "fault_tracks", "replay_live", "Style", "place_side_by_side", "frame_camera",
           "send_animation"]


@dataclass(frozen=True)
class Style:
    """Colours of a replay (RGBA in [0, 1])."""

    ghost: tuple = (0.15, 0.70, 0.30, 0.28)
    fault: tuple = (0.90, 0.05, 0.05, 1.0)
    actual_trace: tuple = (0.85, 0.28, 0.06, 1.0)
    desired_trace: tuple = (0.10, 0.55, 0.22, 1.0)


# ----------------------------------------------------------------------------- inputs
def resolve_result(result) -> SimulationResult:
    """A :class:`SimulationResult`, loading it (with :func:`load_result`'s checks) if a path."""
    if isinstance(result, SimulationResult):
        return result
    if isinstance(result, (str, os.PathLike)):
        return load_result(result)
    raise ParameterError(f"expected a SimulationResult or a result file path, got {type(result).__name__}")


def _check_result(r: SimulationResult) -> None:
    """The checks :func:`load_result` makes on files, for results built in memory."""
    t = np.asarray(r.t)
    T = t.shape[0] if t.ndim == 1 else -1
    if T < 1:
        raise ResultFileError("the result holds no samples (was it simulated with record_every=0?)")
    for name in ("q", "q_ref"):
        a = np.asarray(getattr(r, name))
        if a.ndim != 2 or a.shape[0] != T:
            raise ResultFileError(f"result array {name!r} has shape {a.shape}, expected ({T}, n)")
    for name in ("t", "q", "q_ref"):
        a = np.asarray(getattr(r, name), dtype=float)
        if not np.all(np.isfinite(a)):
            bad = int(np.argmax(~np.isfinite(a).reshape(T, -1).all(axis=1)))
            raise ResultFileError(f"result array {name!r} holds non-finite values (first at sample {bad}, "
                                  f"t = {float(t[bad]) if np.isfinite(t[bad]) else float('nan'):g} s)")
    if T > 1 and np.any(np.diff(t) <= 0):
        raise ResultFileError("result times t are not strictly increasing")
    fa = np.asarray(r.fault_active)
    F = len(r.fault_joints)
    if fa.shape != (T, F):
        raise ResultFileError(f"fault_active has shape {fa.shape}, expected ({T}, {F}) for {F} faults")
    if len(r.fault_labels) != F:
        raise ResultFileError(f"{len(r.fault_labels)} fault labels for {F} faults")


def configurations(result: SimulationResult, arm, idx) -> tuple[np.ndarray, np.ndarray]:
    """The arm model's configurations of the recorded frames ``idx``: actual and desired.

    A fixed-base arm's configuration is its joint angles.  On a free-floating base it is
    the base pose (position, quaternion; recorded as ``signals["base_pose"]``) followed by
    the joints, so the replay shows the base moving; the ghost at q_d rides on the same
    base.
    """
    q, qd = np.asarray(result.q)[idx], np.asarray(result.q_ref)[idx]
    if arm.model.nq == q.shape[1]:
        return q, qd
    base = result.signals.get("base_pose")
    if base is None or arm.model.nq != q.shape[1] + 7:
        raise DimensionError(f"the arm's model has {arm.model.nq} configuration entries and the result "
                             f"{q.shape[1]} joints{'' if base is not None else ' and no recorded base pose'}")
    b = np.asarray(base)[idx]
    return np.concatenate([b, q], axis=1), np.concatenate([b, qd], axis=1)


def check_result_for_arm(result: SimulationResult, arm) -> None:
    """Raise unless ``result`` was recorded on an arm like ``arm`` (same joints, in order).

    A different joint count raises :class:`~dsmc_pin.errors.DimensionError`; the same
    count with other joint names :class:`~dsmc_pin.errors.ResultFileError`; both name
    the result's joints and the arm's.
    """
    _check_result(result)
    n = result.q.shape[1]
    rec_names = result.meta.get("joint_names")
    arm_desc = f"arm {arm.name!r} with joints {arm.joint_names}"
    where = f"recorded on {result.meta.get('arm_name', 'an arm')!r} with joints {rec_names}" if rec_names \
        else "recorded"
    if n != arm.n:
        raise DimensionError(f"the result has {n} joints ({where}); it cannot be replayed on the {arm.n}-joint "
                             f"{arm_desc}")
    if rec_names is not None and list(rec_names) != list(arm.joint_names):
        raise ResultFileError(f"the result was {where}; it does not match the {arm_desc}")
    bad = [int(j) for j in np.asarray(result.fault_joints).ravel() if not 0 <= int(j) < n]
    if bad:
        raise ResultFileError(f"fault joints {bad} out of range for {n} joints")


def resolve_arm(result: SimulationResult, arm=None):
    """The arm to draw ``result`` on: ``arm`` if given (checked), else rebuilt from ``meta['arm']``."""
    if arm is None:
        src = result.meta.get("arm")
        if not src:
            raise ResultFileError("the result does not say which arm it was recorded on (no meta['arm']); "
                                  "pass arm=")
        from ..arm import Arm

        arm = Arm.from_source(src)
    check_result_for_arm(result, arm)
    return arm


# ----------------------------------------------------------------------------- timing
def frame_indices(t: np.ndarray, fps: float) -> np.ndarray:
    """Indices of the samples nearest to the times t0 + k/fps (k = 0, 1, ...), plus the last.

    Consecutive duplicates (a record interval longer than 1/fps) are dropped.
    """
    if isinstance(fps, bool) or not np.isfinite(fps) or fps <= 0 or fps > 1000:
        raise ParameterError(f"fps must be a number in (0, 1000] frames per second, got {fps!r}")
    t = np.asarray(t, dtype=float)
    if t.size == 1:
        return np.zeros(1, dtype=int)
    K = int(np.floor((t[-1] - t[0]) * fps + 1e-9))
    grid = t[0] + np.arange(K + 1) / fps
    idx = np.clip(np.searchsorted(t, grid), 0, t.size - 1)
    prev = np.clip(idx - 1, 0, t.size - 1)
    idx = np.where(np.abs(t[prev] - grid) <= np.abs(t[idx] - grid), prev, idx)
    idx = np.append(idx, t.size - 1)
    return idx[np.concatenate([[True], np.diff(idx) > 0])]


@dataclass(frozen=True)
class FaultTrack:
    """When a set of faults is active: ``intervals`` [(start, end)] in s (end None: to the end)."""

    joint: int
    joint_name: str
    labels: tuple[str, ...]
    intervals: tuple[tuple[float, float | None], ...]
    switches: tuple[tuple[float, bool], ...]   # (time, active) at t0 and at every change


def fault_text(joint_name: str, label: str) -> str:
    """What a person reads about a fault: its URDF joint name, then its label (the name once)."""
    return label if label.startswith(f"{joint_name}:") or label.startswith(f"{joint_name} ") \
        else f"{joint_name}: {label}"


def _track_of(t: np.ndarray, active, joint: int, name: str, labels) -> FaultTrack:
    active = np.asarray(active, dtype=bool)
    change = np.flatnonzero(np.diff(active.astype(np.int8)) != 0) + 1
    switches = [(float(t[0]), bool(active[0]))] + [(float(t[k]), bool(active[k])) for k in change]
    intervals: list[tuple[float, float | None]] = []
    start: float | None = None
    for time, on in switches:
        if on and start is None:
            start = time
        elif not on and start is not None:
            intervals.append((start, time))
            start = None
    if start is not None:
        intervals.append((start, None))
    return FaultTrack(joint, name, tuple(labels), tuple(intervals), tuple(switches))


def fault_tracks(result: SimulationResult, *, per: str = "fault") -> list[FaultTrack]:
    """Activity of each fault (``per="fault"``) or of each faulted joint (``per="joint"``,
    active while any fault on it is), from ``result.fault_active``."""
    names = result.joint_names
    t = np.asarray(result.t, dtype=float)
    fa = np.asarray(result.fault_active, dtype=bool)
    joints = [int(j) for j in np.asarray(result.fault_joints).ravel()]
    if per == "fault":
        return [_track_of(t, fa[:, i], j, names[j], [result.fault_labels[i]]) for i, j in enumerate(joints)]
    if per == "joint":
        out = []
        for j in sorted(set(joints)):
            cols = [i for i, jj in enumerate(joints) if jj == j]
            out.append(_track_of(t, fa[:, cols].any(axis=1), j, names[j], [result.fault_labels[i] for i in cols]))
        return out
    raise ParameterError(f"per must be 'fault' or 'joint', got {per!r}")


# ----------------------------------------------------------------------------- building
@dataclass
class Replay:
    """What :func:`build_replay` drew: the animation clips and facts for overlays."""

    prefix: str
    offset: np.ndarray
    fps: float
    clips: dict = field(default_factory=dict)     # meshcat Path -> AnimationClip
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))   # world, offset included
    radius: float = 1.0
    duration: float = 0.0
    t0: float = 0.0
    frames: int = 0
    info: dict = field(default_factory=dict)      # JSON-able: label, faults, divergence, undrawn links
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))    # scene shift (see frame_camera)

    def animation(self) -> Animation:
        return Animation(clips=dict(self.clips), default_framerate=self.fps)


def _pose_tracks(times_k, T: np.ndarray) -> tuple[AnimationTrack, AnimationTrack]:
    """Position and quaternion (x, y, z, w: three.js order) tracks of 4×4 poses T (K, 4, 4)."""
    import pinocchio as pin

    pos = T[:, :3, 3]
    quat = np.array([pin.Quaternion(R).coeffs() for R in T[:, :3, :3]])  # (x, y, z, w)
    # Keep successive quaternions in one hemisphere so linear interpolation between
    # frames never swings the long way round.
    for k in range(1, len(quat)):
        if np.dot(quat[k], quat[k - 1]) < 0:
            quat[k] = -quat[k]
    return (AnimationTrack("position", "vector3", list(times_k), pos.tolist()),
            AnimationTrack("quaternion", "quaternion", list(times_k), quat.tolist()))


def _bool_track(switches, t_end: float, fps: float, invert: bool = False) -> AnimationTrack:
    frames, values = [], []
    for time, on in switches:
        frames.append(time * fps)
        values.append(bool(on) != invert)
    frames.append(t_end * fps)
    values.append(values[-1])
    return AnimationTrack("visible", "boolean", frames, values)


def _clip(fps, *tracks) -> AnimationClip:
    return AnimationClip(tracks={tr.name: tr for tr in tracks}, fps=fps)


def build_replay(vis, result, arm=None, *, prefix: str = "dsmc", offset=(0.0, 0.0, 0.0), fps: float = 30,
                 label: str | None = None, ghost: bool = True, style: Style = Style()) -> Replay:
    """Draw ``result`` into meshcat visualizer ``vis`` under ``/<prefix>`` and return its clips.

    Objects are sent at once (posed at the first frame, so the scene is right even
    without the animation); the animation itself is not sent: pass
    ``Replay.animation()`` (or several replays' clips merged) to ``vis.set_animation``.
    """
    result = resolve_result(result)
    arm = resolve_arm(result, arm)
    prefix = node_name(prefix)
    offset = np.asarray(offset, dtype=float).reshape(3)
    idx = frame_indices(result.t, fps)
    t = np.asarray(result.t, dtype=float)
    times = t[idx]
    keys = times * fps               # clip time unit: 1/fps s, so animation time = simulated time
    t_end = float(times[-1])
    marm = MeshcatArm(arm)
    Q, Qd = configurations(result, arm, idx)
    poses, poses_d = marm.joint_poses(Q), marm.joint_poses(Qd)
    ee, ee_d = marm.ee_positions(Q), marm.ee_positions(Qd)

    # Extent of the motion (joint origins and end effector, both arms), for labels and camera.
    pts = np.concatenate([poses[:, :, :3, 3].reshape(-1, 3), poses_d[:, :, :3, 3].reshape(-1, 3), ee, ee_d,
                          np.zeros((1, 3))])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    center = (lo + hi) / 2
    radius = float(max(np.linalg.norm(pts - center, axis=1).max() + 0.15, 0.3))

    root = vis[prefix]
    root.delete()
    T_root = np.eye(4)
    T_root[:3, 3] = offset
    root.set_transform(T_root)
    clips: dict = {}
    njm = arm.model.njoints

    # The arm, and the red copies of faulted links.
    by_joint = fault_tracks(result, per="joint")
    faulted = {arm.model.getJointId(arm.joint_names[ft.joint]): ft for ft in by_joint}
    robot = root["robot"]
    marm.draw(robot, sub="normal")
    for jid, ft in faulted.items():
        marm.draw(robot, joints=[jid], sub="fault", rgba=style.fault)
        base = robot[marm.joint_paths[jid]]
        base["fault"].set_property("visible", bool(ft.switches[0][1]))
        base["normal"].set_property("visible", not ft.switches[0][1])
        clips[base["fault"].path] = _clip(fps, _bool_track(ft.switches, t_end, fps))
        clips[base["normal"].path] = _clip(fps, _bool_track(ft.switches, t_end, fps, invert=True))
    for j in range(1, njm):
        node = robot[marm.joint_paths[j]]
        node.set_transform(poses[0, j - 1])
        clips[node.path] = _clip(fps, *_pose_tracks(keys, poses[:, j - 1]))

    # The reference as a translucent ghost (moving joints only: the base does not move).
    if ghost:
        gnode = root["ghost"]
        marm.draw(gnode, joints=range(1, njm), rgba=style.ghost)
        for j in range(1, njm):
            node = gnode[marm.joint_paths[j]]
            node.set_transform(poses_d[0, j - 1])
            clips[node.path] = _clip(fps, *_pose_tracks(keys, poses_d[:, j - 1]))

    # End-effector paths and markers.
    r_mark = 0.025 * radius
    trace = root["trace"]
    trace["desired"].set_object(mg.Line(mg.PointsGeometry(ee_d.T.astype(np.float32)),
                                        material(style.desired_trace, kind="line")))
    m = max(1, int(round(max(0.25, (t_end - times[0]) / 120) * fps)))   # frames per trace chunk
    starts = list(range(0, max(len(times) - 1, 1), m))
    for c, a in enumerate(starts):
        b = min(a + m, len(times) - 1)
        seg = ee[a:b + 1] if b > a else ee[a:a + 1].repeat(2, axis=0)
        node = trace["actual"][f"c{c:03d}"]
        node.set_object(mg.Line(mg.PointsGeometry(seg.T.astype(np.float32)),
                                material(style.actual_trace, kind="line")))
        shown_at = float(times[b])
        node.set_property("visible", bool(shown_at <= times[0]))
        clips[node.path] = _clip(fps, _bool_track([(float(times[0]), bool(shown_at <= times[0])), (shown_at, True)],
                                                  t_end, fps))
    for name, P, rgba in (("actual", ee, style.actual_trace), ("desired", ee_d, style.desired_trace)):
        node = root["ee"][name]
        node.set_object(mg.Sphere(r_mark), material(rgba))
        T = np.eye(4)
        T[:3, 3] = P[0]
        node.set_transform(T)
        clips[node.path] = _clip(fps, AnimationTrack("position", "vector3", list(keys), P.tolist()))

    # Labels: a title, and one per fault while it is active (stacked above the arm).
    ctrl = result.meta.get("controller", {})
    ctrl_name = ctrl.get("name", "") if isinstance(ctrl, dict) else str(ctrl)
    title = label if label is not None else " · ".join(x for x in (ctrl_name, arm.name) if x)
    size = 0.7 * radius
    z_top = hi[2] + 0.05 * radius
    labels = root["labels"]
    tnode = labels["title"]
    tnode.set_object(TextSprite(title or prefix, size=size))
    T = np.eye(4)
    T[:3, 3] = [center[0], center[1], z_top]
    tnode.set_transform(T)
    per_fault = fault_tracks(result, per="fault")
    for i, ft in enumerate(per_fault):
        node = labels[f"fault{i}"]
        node.set_object(TextSprite(f"FAULT {fault_text(ft.joint_name, ft.labels[0])}", size=1.6 * size,
                                   font_size=36))
        T = np.eye(4)
        T[:3, 3] = [center[0], center[1], z_top + (i + 1) * 0.12 * radius]
        node.set_transform(T)
        node.set_property("visible", bool(ft.switches[0][1]))
        clips[node.path] = _clip(fps, _bool_track(ft.switches, t_end, fps))

    info = {
        "prefix": prefix, "label": title, "arm": arm.name, "controller": ctrl_name,
        "joint_names": list(arm.joint_names), "t0": float(times[0]), "t_end": t_end,
        "frames": int(len(times)), "fps": float(fps),
        "diverged": bool(result.diverged), "diverged_time": result.meta.get("diverged_time"),
        "diverged_reason": result.meta.get("diverged_reason"),
        "stick_figure": marm.stick_figure, "geometry_error": getattr(arm, "geometry_error", None),
        "undrawn": list(marm.undrawn),
        "faults": [{"label": ft.labels[0], "joint": ft.joint, "joint_name": ft.joint_name,
                    "text": fault_text(ft.joint_name, ft.labels[0]),
                    "intervals": [list(iv) for iv in ft.intervals]} for ft in per_fault],
    }
    return Replay(prefix=prefix, offset=offset, fps=float(fps), clips=clips, center=center + offset,
                  radius=radius, duration=t_end - float(times[0]), t0=float(times[0]), frames=len(times), info=info)


# ----------------------------------------------------------------------------- layout
def _next_to(last: Replay, rep: Replay) -> np.ndarray:
    """The offset that puts ``rep`` beside ``last`` along +x, clear of both arms' extents."""
    x = last.center[0] + (last.radius + rep.radius) * 1.1 - (rep.center - rep.offset)[0]
    return np.array([x, 0.0, 0.0])


def place_side_by_side(vis, replays) -> None:
    """Move replays 2, 3, ... next to the previous one along +x (for comparisons)."""
    for prev, rep in zip(replays, replays[1:], strict=False):
        _move(vis, rep, _next_to(prev, rep))


def _move(vis, rep: Replay, offset: np.ndarray) -> None:
    rep.center = rep.center - rep.offset + offset
    rep.offset = offset
    _place_root(vis, rep)


def _place_root(vis, rep: Replay) -> None:
    T = np.eye(4)
    T[:3, 3] = rep.offset - rep.shift
    vis[rep.prefix].set_transform(T)


def frame_camera(vis, replays, *, aspect: float = 1.6) -> None:
    """Frame all ``replays``: seen from the front (−y), a little from the right and above.

    Moves the replays' root nodes (see :func:`~dsmc_pin.viz.scene.set_view`), so call
    it again whenever a replay is added.
    """
    if not replays:
        return
    lo = np.min([r.center - r.radius for r in replays], axis=0)
    hi = np.max([r.center + r.radius for r in replays], axis=0)
    target = (lo + hi) / 2
    half_w, half_h = (hi - lo)[0] / 2, (hi - lo)[2] / 2
    fov = np.radians(75.0)                 # meshcat's camera, vertical field of view
    dist = 0.85 * max(half_h, half_w / aspect) / np.tan(fov / 2) + (hi - lo)[1] / 2
    direction = np.array([0.2, -1.0, 0.3])
    for r in replays:
        r.shift = target
        _place_root(vis, r)
    set_view(vis, target, target + dist * direction / np.linalg.norm(direction))


# ----------------------------------------------------------------------------- live
class _Session:
    """The replays sent to one meshcat window, so that later ones join the animation."""

    def __init__(self):
        self.replays: dict[str, Replay] = {}


_SESSIONS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def send_animation(vis, replays, *, play: bool = True) -> None:
    """One ``set_animation`` holding the clips of all ``replays`` (meshcat keeps one animation)."""
    clips = {}
    fps = 30.0
    for r in replays:
        clips.update(r.clips)
        fps = r.fps
    vis.set_animation(Animation(clips=clips, default_framerate=fps), play=play, repetitions=1)


def replay_live(result, *, viewer=None, zmq_url: str | None = None, fps: float = 30, arm=None,
                open_browser: bool = False, prefix: str = "dsmc", offset=None, label: str | None = None,
                ghost: bool = True, play: bool = True):
    """Stream a replay of ``result`` to a meshcat viewer and return the viewer.

    Viewer: ``viewer`` (a ``meshcat.Visualizer``) if given; else one connected to the
    server at ``zmq_url``; else a new :class:`~dsmc_pin.viz.server.LoopbackMeshcatServer`
    (127.0.0.1 only), kept alive as ``viewer.window.server`` until
    ``viewer.window.server.close()`` or interpreter exit.

    Side by side: call again with the same viewer and another ``prefix``; replays
    with distinct prefixes accumulate in one animation (they restart together) and,
    unless ``offset`` (m, world) is given, are placed next to each other along x.
    Replaying a prefix again replaces that replay.  Prints the web URL.
    """
    from .server import LoopbackMeshcatServer, connect_visualizer

    result = resolve_result(result)
    arm = resolve_arm(result, arm)
    if viewer is not None and not hasattr(viewer, "window") and hasattr(viewer, "viewer"):
        viewer = viewer.viewer          # a pinocchio MeshcatVisualizer: use its meshcat viewer
    if viewer is None:
        if zmq_url is not None:
            viewer = connect_visualizer(zmq_url)
        else:
            server = LoopbackMeshcatServer().start()
            viewer = server.visualizer()
    session = _SESSIONS.setdefault(viewer.window, _Session())
    prefix = node_name(prefix)
    first = not session.replays
    if first:
        set_background(viewer)
    previous = session.replays.pop(prefix, None)
    auto_place = offset is None and previous is None and bool(session.replays)
    if offset is None:
        offset = previous.offset if previous is not None else np.zeros(3)
    rep = build_replay(viewer, result, arm, prefix=prefix, offset=offset, fps=fps, label=label, ghost=ghost)
    if auto_place:
        _move(viewer, rep, _next_to(list(session.replays.values())[-1], rep))
    session.replays[prefix] = rep
    frame_camera(viewer, list(session.replays.values()))
    send_animation(viewer, list(session.replays.values()), play=play)
    url = viewer.url()
    print(f"dsmc-pin replay {prefix!r} ({rep.frames} frames, {rep.duration:.3g} s): {url}")
    if rep.info["undrawn"]:
        print("  not drawn: " + "; ".join(f"{u['link']} ({u['reason']})" for u in rep.info["undrawn"]))
    if open_browser:
        viewer.open()
    return viewer
