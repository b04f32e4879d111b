"""Meshcat replays (dsmc_pin.viz) without a browser: the HTML file, the loopback server, errors.

The results replayed here are synthetic (q(t) in closed form, faults on a known
schedule) so that what the page must contain is known independently of the
simulator; one test replays a real (short) simulation.
"""

from __future__ import annotations

import base64
import os
import re
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from dsmc_pin import Arm, DimensionError, ParameterError, ResultFileError

pytest.importorskip("meshcat")

from helpers import UR5_POSE, synthetic_result  # noqa: E402

from dsmc_pin.viz import LoopbackMeshcatServer, MeshcatServerError, export_html, replay_live  # noqa: E402
from dsmc_pin.viz.html import read_html_scene, recording_visualizer  # noqa: E402
from dsmc_pin.viz.replay import fault_tracks, frame_indices  # noqa: E402


# ----------------------------------------------------------------------------- helpers
def _proc_listen(kind: str) -> dict[int, tuple[str, int]]:
    """inode -> (hex local address, port) of LISTEN sockets in /proc/net/<kind>."""
    out = {}
    path = Path("/proc/net") / kind
    if not path.exists():
        return out
    for line in path.read_text().splitlines()[1:]:
        f = line.split()
        if f[3] == "0A":  # TCP_LISTEN
            addr, port = f[1].rsplit(":", 1)
            out[int(f[9])] = (addr, int(port, 16))
    return out


def _pids_of_tree(pid: int) -> list[int]:
    try:
        import psutil

        p = psutil.Process(pid)
        return [pid] + [c.pid for c in p.children(recursive=True)]
    except ImportError:
        pids, todo = [], [pid]
        while todo:
            p = todo.pop()
            pids.append(p)
            for task in Path(f"/proc/{p}/task").glob("*"):
                kids = (task / "children").read_text().split() if (task / "children").exists() else []
                todo.extend(int(k) for k in kids)
        return pids


def listening_sockets_of_tree(pid: int | None = None) -> set[tuple[str, int]]:
    """(local address, port) of the TCP LISTEN sockets owned by ``pid`` and its descendants."""
    listen = {**_proc_listen("tcp"), **_proc_listen("tcp6")}
    found = set()
    for p in _pids_of_tree(os.getpid() if pid is None else pid):
        for fd in Path(f"/proc/{p}/fd").glob("*") if Path(f"/proc/{p}/fd").exists() else []:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            m = re.match(r"socket:\[(\d+)\]", target)
            if m and int(m.group(1)) in listen:
                found.add(listen[int(m.group(1))])
    return found


def animation(cmds):
    anims = [c for c in cmds if c["type"] == "set_animation"]
    assert len(anims) == 1, "one animation per page"
    return {a["path"]: a["clip"] for a in anims[0]["animations"]}


# ----------------------------------------------------------------------------- unit pieces
def test_frame_indices_decimate_to_fps_and_keep_the_last_sample():
    t = np.arange(0, 10.0005, 0.001)
    idx = frame_indices(t, 30)
    assert idx[0] == 0 and idx[-1] == t.size - 1
    assert abs(len(idx) - (30 * 10 + 1)) <= 1
    assert np.allclose(np.diff(t[idx])[:-1], 1 / 30, atol=0.0011)
    # Coarser records than the frame rate: every sample once.
    assert np.array_equal(frame_indices(np.arange(0, 1.01, 0.1), 30), np.arange(11))
    with pytest.raises(ParameterError):
        frame_indices(t, 0)


def test_fault_tracks_follow_fault_active(paper_arm):
    r = synthetic_result(paper_arm, faults=((1, 1.0, 2.0), (1, 2.5, None), (0, 0.5, None)))
    per_fault = fault_tracks(r)
    assert [ft.intervals for ft in per_fault] == [((1.0, 2.0),), ((2.5, None),), ((0.5, None),)]
    per_joint = {ft.joint: ft for ft in fault_tracks(r, per="joint")}
    assert per_joint[1].intervals == ((1.0, 2.0), (2.5, None))
    assert per_joint[1].switches == ((0.0, False), (1.0, True), (2.0, False), (2.5, True))


# ----------------------------------------------------------------------------- HTML export
def test_export_html_is_self_contained_with_fps_frames_and_a_fault_colour(tmp_path, paper_arm):
    r = synthetic_result(paper_arm, duration=4.0, dt=0.001, faults=((1, 1.0, None),))
    before = listening_sockets_of_tree()
    path = export_html(r, tmp_path / "replay.html", fps=30)
    after = listening_sockets_of_tree()
    assert after <= before, f"export left listening sockets {after - before}"

    text = path.read_text(encoding="utf-8")
    assert 0.5e6 < path.stat().st_size < 5e6
    assert not re.search(r"<script[^>]*\bsrc\s*=", text, re.I), "scripts must be inlined"
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", text, re.I), "no remote resources"
    assert "MeshCat.Viewer" in text and "viewer.connect(" not in text

    cmds, overlay = read_html_scene(path)
    clips = animation(cmds)
    # One pose per joint group and frame: fps × duration (+1 for t = 0).
    pos = clips["/meshcat/dsmc/robot/j2_joint2"]["tracks"]
    frames = {tr["name"]: len(tr["keys"]) for tr in pos}
    assert abs(frames[".position"] - (30 * 4 + 1)) <= 1 and frames[".quaternion"] == frames[".position"]
    assert overlay["runs"][0]["frames"] == frames[".position"]
    # Animation time is simulated time: last key / clip fps = duration.
    keys = pos[0]["keys"]
    assert keys[-1]["time"] / clips["/meshcat/dsmc/robot/j2_joint2"]["fps"] == pytest.approx(4.0, abs=1e-3)

    # The link moved by joint 2 has a red copy, shown from the fault onset on (and the normal one hidden).
    red = [c for c in cmds if c["type"] == "set_object" and "/robot/j2_joint2/fault/" in c["path"]]
    assert red and all(c["object"]["materials"][0]["color"] == 0xE60D0D for c in red)
    vis_fault = clips["/meshcat/dsmc/robot/j2_joint2/fault"]["tracks"][0]
    assert vis_fault["name"] == ".visible" and vis_fault["type"] == "boolean"
    switches = [(k["time"] / 30, k["value"]) for k in vis_fault["keys"]]
    assert switches[0] == (0.0, False) and switches[1][1] is True and switches[1][0] == pytest.approx(1.0, abs=1e-6)
    normal = clips["/meshcat/dsmc/robot/j2_joint2/normal"]["tracks"][0]["keys"]
    assert [k["value"] for k in normal] == [not v for _, v in switches]
    assert "/meshcat/dsmc/robot/j1_joint1/fault" not in clips, "joint 1 has no fault"
    # Ghost, traces, markers and labels are all there.
    paths = {c["path"] for c in cmds if c["type"] == "set_object"}
    for p in ("/meshcat/dsmc/trace/desired", "/meshcat/dsmc/ee/actual", "/meshcat/dsmc/ee/desired",
              "/meshcat/dsmc/labels/title", "/meshcat/dsmc/labels/fault0"):
        assert p in paths
    assert any(p.startswith("/meshcat/dsmc/ghost/j2_joint2/") for p in paths)
    assert overlay["runs"][0]["faults"] == [{"label": "k1 = 0.5 from 1 s", "joint": 1, "joint_name": "joint2",
                                             "text": "joint2: k1 = 0.5 from 1 s", "intervals": [[1.0, None]]}]


def test_export_html_40s_paper_run_stays_small(tmp_path, paper_arm):
    r = synthetic_result(paper_arm, duration=40.0, dt=0.001, faults=((1, 25.0, None), (0, 30.0, None)))
    path = export_html(r, tmp_path / "paper40.html", fps=30)
    size = path.stat().st_size
    assert size < 5e6, f"{size / 1e6:.2f} MB"   # measured 1.64 MB; the limit asked for is 20 MB
    clips = animation(read_html_scene(path)[0])
    n_keys = len(clips["/meshcat/dsmc/robot/j1_joint1"]["tracks"][0]["keys"])
    assert abs(n_keys - 1201) <= 1


def test_export_html_of_a_real_simulation(tmp_path, paper_arm):
    from dsmc_pin.controllers import make_controller
    from dsmc_pin.disturbances import paper_disturbance
    from dsmc_pin.faults import LossOfEffectiveness
    from dsmc_pin.references import paper_reference
    from dsmc_pin.simulation import simulate

    r = simulate(paper_arm, make_controller("dsmc", paper_arm), paper_reference(), [0.5, 0],
                 faults=[LossOfEffectiveness(1, 0.2, factor=0.5)], disturbance=paper_disturbance(),
                 duration=0.5, dt=1e-3)
    saved = r.save(tmp_path / "r.npz")
    path = export_html(saved, tmp_path / "r.html", fps=30)        # arm rebuilt from meta['arm']
    cmds, overlay = read_html_scene(path)
    assert overlay["runs"][0]["faults"][0]["intervals"][0][0] == pytest.approx(0.2, abs=1e-3)
    assert overlay["runs"][0]["controller"] == "dsmc"


def test_export_html_side_by_side(tmp_path, paper_arm):
    a = synthetic_result(paper_arm, faults=((1, 1.0, None),))
    b = synthetic_result(paper_arm, faults=())
    path = export_html([a, b], tmp_path / "two.html", labels=["FTC", "no FTC"], prefixes=["ftc", "plain"])
    cmds, overlay = read_html_scene(path)
    clips = animation(cmds)
    assert any(p.startswith("/meshcat/ftc/") for p in clips) and any(p.startswith("/meshcat/plain/") for p in clips)
    roots = {c["path"]: np.array(c["matrix"]).reshape(4, 4).T[:3, 3] for c in cmds
             if c["type"] == "set_transform" and c["path"] in ("/meshcat/ftc", "/meshcat/plain")}
    # The swept regions (base to end effector, along x) must not overlap.
    xa = [paper_arm.end_effector_position(q)[0] for q in a.q[::10]] + [0.0]
    xb = [paper_arm.end_effector_position(q)[0] for q in b.q[::10]] + [0.0]
    assert roots["/meshcat/plain"][0] + min(xb) > roots["/meshcat/ftc"][0] + max(xa)
    assert [run["label"] for run in overlay["runs"]] == ["FTC", "no FTC"]
    with pytest.raises(ParameterError):
        export_html([a, b], tmp_path / "x.html", prefixes=["same", "same"])


@pytest.mark.slow
def test_ur5_meshes_are_binary_triangles(tmp_path, ur5_arm):
    r = synthetic_result(ur5_arm, duration=2.0, dt=0.01, faults=((2, 1.0, None),), pose=UR5_POSE)
    path = export_html(r, tmp_path / "ur5.html", fps=30)
    size = path.stat().st_size
    # Seven meshes, ~1.7 MB of triangles per copy (arm + ghost + the red forearm), plus the viewer.
    assert 3e6 < size < 12e6, f"{size / 1e6:.2f} MB"
    cmds, _ = read_html_scene(path)
    geoms = [g for c in cmds if c["type"] == "set_object" and "/robot/" in c["path"]
             for g in c["object"]["geometries"]]
    assert geoms and all(g["type"] == "BufferGeometry" for g in geoms)


def test_arm_without_visuals_is_drawn_as_a_stick_figure(tmp_path):
    arm = Arm.paper()
    arm.visual_model = None               # as when a URDF's meshes cannot be found
    path = export_html(synthetic_result(arm), tmp_path / "stick.html", arm=arm)
    _, overlay = read_html_scene(path)
    assert overlay["runs"][0]["stick_figure"] is True


# ----------------------------------------------------------------------------- errors
def test_result_from_another_arm_is_rejected(tmp_path, paper_arm, ur5_arm):
    r = synthetic_result(paper_arm)
    with pytest.raises(DimensionError, match="2 joints"):
        export_html(r, tmp_path / "x.html", arm=ur5_arm)
    renamed = synthetic_result(paper_arm)
    renamed.meta["joint_names"] = ["shoulder", "elbow"]
    with pytest.raises(ResultFileError, match="shoulder"):
        export_html(renamed, tmp_path / "y.html", arm=paper_arm)
    assert not list(tmp_path.glob("*.html")), "no page may be written for a bad input"


def test_bad_result_files_raise_result_file_errors(tmp_path, paper_arm):
    r = synthetic_result(paper_arm)
    good = r.save(tmp_path / "good.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ResultFileError, match="truncated"):
        export_html(truncated, tmp_path / "t.html")

    r.q[7, 1] = np.nan
    with pytest.raises(ResultFileError, match="non-finite"):
        export_html(r, tmp_path / "n.html")               # in memory
    nan_file = tmp_path / "nan.npz"
    r.save(nan_file)
    with pytest.raises(ResultFileError, match="non-finite"):
        export_html(nan_file, tmp_path / "n.html")        # from a file

    anonymous = synthetic_result(paper_arm)
    del anonymous.meta["arm"]
    with pytest.raises(ResultFileError, match="arm="):
        export_html(anonymous, tmp_path / "a.html")
    export_html(anonymous, tmp_path / "a.html", arm=paper_arm)   # fine with the arm given
    with pytest.raises(ParameterError, match="fps"):
        export_html(synthetic_result(paper_arm), tmp_path / "f.html", fps=-1)
    assert sorted(p.name for p in tmp_path.glob("*.html")) == ["a.html"]


# ----------------------------------------------------------------------------- live
def test_replay_live_accumulates_side_by_side_in_one_viewer(paper_arm, capsys):
    vis = recording_visualizer()          # any meshcat viewer: here one that records
    a = synthetic_result(paper_arm, faults=((1, 1.0, None),))
    b = synthetic_result(paper_arm, faults=())
    assert replay_live(a, viewer=vis, prefix="ftc") is vis
    replay_live(b, viewer=vis, prefix="plain")
    replay_live(b, viewer=vis, prefix="plain")   # again: replaces, does not add
    cmds = vis.window.commands()
    import umsgpack

    decoded = [umsgpack.unpackb(c) for c in cmds]
    clips = animation(decoded)
    assert {p.split("/")[2] for p in clips} == {"ftc", "plain"}
    roots = {c["path"]: np.array(c["matrix"]).reshape(4, 4).T[:3, 3] for c in decoded
             if c["type"] == "set_transform" and c["path"] in ("/meshcat/ftc", "/meshcat/plain")}
    xs = [paper_arm.end_effector_position(q)[0] for q in b.q[::10]] + [0.0]
    assert roots["/meshcat/plain"][0] + min(xs) > roots["/meshcat/ftc"][0] + max(xs)
    assert "dsmc-pin replay 'plain'" in capsys.readouterr().out


def _listen_entries_for_ports(ports) -> list[tuple[str, str, int]]:
    out = []
    for kind in ("tcp", "tcp6"):
        for addr, port in _proc_listen(kind).values():
            if port in ports:
                out.append((kind, addr, port))
    return out


@pytest.mark.slow
def test_loopback_server_binds_127_0_0_1_only_and_leaves_nothing(paper_arm):
    with LoopbackMeshcatServer() as server:
        pid = server.pid
        zmq_port, web_port = server.ports
        entries = _listen_entries_for_ports({zmq_port, web_port})
        assert {p for _, _, p in entries} == {zmq_port, web_port}
        assert all(kind == "tcp" and addr == "0100007F" for kind, addr, _ in entries), entries
        assert server.web_url.startswith("http://127.0.0.1:") and server.zmq_url.startswith("tcp://127.0.0.1:")
        # The web server answers on the loopback, and the replay reaches the server's scene.
        import urllib.error
        import urllib.request

        assert b"MeshCat" in urllib.request.urlopen(server.web_url, timeout=5).read()
        forged = urllib.request.Request(server.web_url, headers={"Host": f"evil.example:{web_port}"})
        with pytest.raises(urllib.error.HTTPError, match="403"):
            urllib.request.urlopen(forged, timeout=5)        # DNS-rebinding guard
        vis = replay_live(synthetic_result(paper_arm), zmq_url=server.zmq_url, prefix="live")
        assert "/live/robot/" in "".join(_scene_paths(vis.static_html()))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (Path(f"/proc/{pid}").exists() or _listen_entries_for_ports(
            {zmq_port, web_port})):
        time.sleep(0.1)
    assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    assert not _listen_entries_for_ports({zmq_port, web_port})
    assert not server.running


def _scene_paths(static_html: str) -> list[str]:
    """Paths of the commands in meshcat's own static page (base64 data: URLs of msgpack)."""
    import umsgpack

    out = []
    for b64 in re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", static_html):
        out.append(str(umsgpack.unpackb(base64.b64decode(b64)).get("path", "")))
    return out


def test_replay_live_starts_its_own_loopback_server(paper_arm, capsys):
    vis = replay_live(synthetic_result(paper_arm, duration=0.5))
    server = vis.window.server
    try:
        assert server.running and vis.url() == server.web_url
        out = capsys.readouterr().out
        assert out.count(server.web_url) == 1, out      # the URL once (meshcat's own print is silenced)
        assert all(addr == "0100007F" for _, addr, _ in _listen_entries_for_ports(set(server.ports)))
    finally:
        server.close()
    assert not server.running


@pytest.mark.slow
def test_unreachable_zmq_url_fails_fast(paper_arm):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()                              # nothing listens there now
    t0 = time.monotonic()
    with pytest.raises(MeshcatServerError, match="no meshcat server"):
        replay_live(synthetic_result(paper_arm, duration=0.5), zmq_url=f"tcp://127.0.0.1:{port}")
    assert time.monotonic() - t0 < 10
