"""One self-contained HTML file that replays results in a browser, with no server and no network.

meshcat's ``Visualizer.static_html()`` asks a running meshcat server for its scene
and inlines the viewer's JavaScript bundle.  We build the same page without a
server: :class:`RecordingWindow` stands in for meshcat's ``ViewerWindow`` and keeps
the scene in memory exactly as the server's scene tree does, so no process is
started and no port is opened.  The page holds

* meshcat's viewer bundle (``main.min.js``, ~0.85 MB) inlined;
* the scene commands (msgpack, single-precision floats, base64), applied in
  order, synchronously, when the page loads (meshcat's own page fetches one
  ``data:`` URL per command, whose order the browser does not guarantee);
* an overlay: simulated time, play/pause, a time slider, and each fault with
  its state at the current time; ``window.dsmc`` exposes the same controls to
  scripts (``dsmc.seek(t)``, ``dsmc.play()``, ``dsmc.pause()``, ``dsmc.time()``).

Nothing in the page refers to another file or host; opened from disk it works offline.
"""

from __future__ import annotations

import base64
import html as _html
import json
import os
from pathlib import Path

import umsgpack
from meshcat.servers.tree import SceneTree, find_node, walk
from meshcat.visualizer import Visualizer

from ..atomic import atomic_write_text
from ..errors import OutputError, ParameterError
from .replay import (
    Replay,
    build_replay,
    frame_camera,
    place_side_by_side,
    resolve_arm,
    resolve_result,
)
from .scene import set_background

__all__ = ["RecordingWindow", "export_html", "scene_html", "read_html_scene", "recording_visualizer"]

_VIEWER_JS = Path(str(__import__("meshcat").__file__)).parent / "viewer" / "dist" / "main.min.js"


class RecordingWindow:
    """A meshcat window that records commands instead of sending them to a server.

    ``meshcat.Visualizer(window=RecordingWindow())`` accepts every call a live viewer
    does.  Like meshcat's server, it keeps per path the last object, its properties
    since that object, the last transform, and the last animation (a later
    ``set_object`` or ``delete`` supersedes earlier commands), so the page replays
    the final scene, not the history.
    """

    web_url = "(recorded in memory: no server)"

    def __init__(self, float_precision: str = "single"):
        self.tree = SceneTree()
        self.float_precision = float_precision

    def send(self, command) -> None:
        data = command.lower()
        packed = umsgpack.packb(data, force_float_precision=self.float_precision)
        path = [p for p in data.get("path", "").split("/") if p]
        kind = data["type"]
        if kind == "delete":
            if path:
                parent = find_node(self.tree, path[:-1])
                parent.pop(path[-1], None)
            else:
                self.tree = SceneTree()
            return
        node = find_node(self.tree, path)
        if kind == "set_object":
            node.object, node.properties = packed, []
        elif kind == "set_transform":
            node.transform = packed
        elif kind == "set_property":
            node.properties.append(packed)
        elif kind == "set_animation":
            node.animation = packed
        else:
            raise ParameterError(f"a recorded meshcat scene cannot hold a {kind!r} command")

    def commands(self) -> list[bytes]:
        """The scene as packed commands: objects, properties, transforms, animations last."""
        first, last = [], []
        for node in walk(self.tree):
            if node.object is not None:
                first.append(node.object)
            first.extend(node.properties)
            if node.transform is not None:
                first.append(node.transform)
            if node.animation is not None:
                last.append(node.animation)
        return first + last

    # What meshcat.Visualizer may call on a window besides send().
    def open(self):
        return self

    def wait(self):
        return "ok"

    def get_scene(self) -> str:
        return scene_html(self)


def recording_visualizer() -> Visualizer:
    """A ``meshcat.Visualizer`` writing to a fresh :class:`RecordingWindow`."""
    return Visualizer(window=RecordingWindow())


def _script_json(obj) -> str:
    # JSON inside <script>: "</" must not appear (it could close the script element).
    return json.dumps(obj, separators=(",", ":")).replace("</", "<\\/")


def scene_html(window: RecordingWindow, *, title: str = "meshcat", overlay: dict | None = None) -> str:
    """The page for a recorded scene (``overlay``: the data of the dsmc overlay, or None)."""
    js = _VIEWER_JS.read_text(encoding="utf-8")
    if "</script" in js.lower():  # pragma: no cover - would break inlining; meshcat's own page relies on it too
        raise ParameterError("meshcat's viewer bundle contains '</script'; it cannot be inlined")
    cmds = [base64.b64encode(c).decode("ascii") for c in window.commands()]
    return _PAGE.format(
        title=_html.escape(title),
        viewer_js=js,
        commands=_script_json(cmds),
        overlay=_script_json(overlay or {}),
        overlay_js=_OVERLAY_JS if overlay else "",
    )


def export_html(result, path, *, fps: float = 30, arm=None, labels=None, prefixes=None, ghost: bool = True,
                title: str | None = None) -> Path:
    """Write one self-contained HTML file replaying ``result`` and return its path.

    ``result`` is a :class:`~dsmc_pin.results.SimulationResult` or a result file, or a
    list of them to show side by side (``arm``, ``labels``, ``prefixes`` then lists
    too, or one arm for all).  Frames: ``fps`` per simulated second.  The file needs
    no server and no network (see the module doc); no process or port is opened.

    Raises :class:`~dsmc_pin.errors.ResultFileError` / ``DimensionError`` for a bad
    result or one recorded on another arm, before anything is written.
    """
    results = list(result) if isinstance(result, (list, tuple)) else [result]
    if not results:
        raise ParameterError("export_html needs at least one result")
    k = len(results)
    arms = list(arm) if isinstance(arm, (list, tuple)) else [arm] * k
    labels = list(labels) if labels is not None else [None] * k
    prefixes = list(prefixes) if prefixes is not None else (["dsmc"] if k == 1 else [f"run{i}" for i in range(k)])
    for name, seq in (("arm", arms), ("labels", labels), ("prefixes", prefixes)):
        if len(seq) != k:
            raise ParameterError(f"{name} has {len(seq)} entries for {k} results")
    if len(set(prefixes)) != k:
        raise ParameterError(f"prefixes must be distinct, got {prefixes}")

    # Validate everything first: a bad input must not leave a half-written page.
    loaded = [resolve_result(r) for r in results]
    arms = [resolve_arm(r, a) for r, a in zip(loaded, arms, strict=True)]

    vis = recording_visualizer()
    set_background(vis)
    replays: list[Replay] = [build_replay(vis, r, a, prefix=p, fps=fps, label=lab, ghost=ghost)
                             for r, a, p, lab in zip(loaded, arms, prefixes, labels, strict=True)]
    place_side_by_side(vis, replays)
    frame_camera(vis, replays)
    from .replay import send_animation

    send_animation(vis, replays, play=True)
    overlay = {
        "runs": [r.info for r in replays],
        "t0": min(r.t0 for r in replays),
        "t_end": max(r.t0 + r.duration for r in replays),
        "fps": float(fps),
    }
    page_title = title or "dsmc-pin replay: " + " | ".join(r.info["label"] for r in replays)
    page = scene_html(vis.window, title=page_title, overlay=overlay)

    path = Path(path)
    if path.suffix.lower() not in (".html", ".htm"):
        path = path.with_suffix(".html")
    if path.is_dir():
        raise OutputError(f"--html {str(path)!r} is a folder; give a file name")
    return atomic_write_text(path, page)


def read_html_scene(path: str | os.PathLike) -> tuple[list[dict], dict]:
    """The scene commands (decoded) and overlay data of a page written by :func:`export_html`.

    For tests and debugging: ``commands`` are the dicts meshcat's viewer receives.
    """
    text = Path(path).read_text(encoding="utf-8")
    start = text.index(_CMDS_MARK) + len(_CMDS_MARK)
    cmds = json.loads(text[start:text.index(";\n", start)])
    start = text.index(_OVERLAY_MARK) + len(_OVERLAY_MARK)
    overlay = json.loads(text[start:text.index(";\n", start)].replace("<\\/", "</"))
    return [umsgpack.unpackb(base64.b64decode(c)) for c in cmds], overlay


_CMDS_MARK = "  var cmds = "
_OVERLAY_MARK = "var DSMC_OVERLAY = "

_PAGE = """<!DOCTYPE html>
<html>
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
  body {{ margin: 0; font-family: system-ui, sans-serif; }}
  #meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; background: linear-gradient(#f7f7f9, #b9c0cc); }}
  #dsmc-hud {{ position: absolute; left: 10px; bottom: 10px; padding: 8px 10px; min-width: 320px;
              background: rgba(255, 255, 255, 0.86); border-radius: 6px; font-size: 13px;
              box-shadow: 0 1px 4px rgba(0, 0, 0, 0.25); }}
  #dsmc-hud .row {{ display: flex; align-items: center; gap: 8px; margin: 2px 0; }}
  #dsmc-hud input[type=range] {{ flex: 1; }}
  #dsmc-time {{ font-variant-numeric: tabular-nums; font-weight: 600; min-width: 9em; }}
  #dsmc-hud .fault {{ color: #555; }}
  #dsmc-hud .fault.on {{ color: #d00; font-weight: 600; }}
  #dsmc-hud .run {{ font-weight: 600; margin-top: 4px; }}
  #dsmc-hud .undrawn {{ color: #8a5a00; }}
  #dsmc-hud .legend span {{ margin-right: 10px; }}
</style>
</head>
<body>
<div id="meshcat-pane"></div>
<script>
{viewer_js}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
(function () {{
  var cmds = {commands};
  for (var i = 0; i < cmds.length; i++) {{
    var bin = atob(cmds[i]);
    var bytes = new Uint8Array(bin.length);
    for (var k = 0; k < bin.length; k++) bytes[k] = bin.charCodeAt(k);
    viewer.handle_command_bytearray(bytes);
  }}
}})();
var DSMC_OVERLAY = {overlay};
{overlay_js}
</script>
</body>
</html>
"""

_OVERLAY_JS = r"""
(function () {
  var A = viewer.animator, D = DSMC_OVERLAY;
  var hud = document.createElement("div");
  hud.id = "dsmc-hud";
  function esc(s) { var d = document.createElement("div"); d.textContent = String(s); return d.innerHTML; }
  var html = '<div class="row"><button id="dsmc-play">pause</button>' +
             '<span id="dsmc-time"></span></div>' +
             '<div class="row"><input id="dsmc-slider" type="range" min="' + D.t0 + '" max="' + D.t_end +
             '" step="' + (1 / D.fps) + '" value="' + D.t0 + '"></div>' +
             '<div class="row legend"><span style="color:#d9480f">&#9679; actual EE path</span>' +
             '<span style="color:#1a8c38">&#9679; desired EE path / ghost arm</span>' +
             '<span style="color:#e60d0d">&#9632; faulted link</span></div>';
  D.runs.forEach(function (run, r) {
    html += '<div class="run">' + esc(run.label) + (run.diverged ? ' <span style="color:#d00">(diverged at ' +
            esc(run.diverged_time) + ' s: ' + esc(run.diverged_reason) + ')</span>' : '') + '</div>';
    if (run.undrawn && run.undrawn.length) {
      html += '<div class="undrawn">not drawn: ' + run.undrawn.map(function (u) {
        return esc(u.link) + ' (' + esc(u.reason) + ')'; }).join('; ') + '</div>';
    }
    if (!run.faults.length) html += '<div class="fault">no faults</div>';
    run.faults.forEach(function (f, i) {
      html += '<div class="fault" id="dsmc-f' + r + '-' + i + '">&#9679; ' + esc(f.text || f.label) + '</div>';
    });
  });
  hud.innerHTML = html;
  document.body.appendChild(hud);
  var timeEl = document.getElementById("dsmc-time"), slider = document.getElementById("dsmc-slider");
  var button = document.getElementById("dsmc-play");
  function active(f, t) {
    return f.intervals.some(function (iv) { return t >= iv[0] && (iv[1] === null || t < iv[1]); });
  }
  function now() { return Math.max(D.t0, Math.min(D.t_end, A.time)); }
  function seek(t) {
    t = Math.max(D.t0, Math.min(D.t_end, Number(t)));
    A.pause(); A.seek(t); A.display_progress(t); update();
    return t;
  }
  function play() { if (!A.playing) { if (now() >= D.t_end - 1e-9) seek(D.t0); A.play(); } update(); }
  function pause() { A.pause(); update(); }
  var dragging = false;
  slider.addEventListener("input", function () { dragging = true; seek(slider.value); });
  slider.addEventListener("change", function () { dragging = false; });
  button.addEventListener("click", function () { if (A.playing) pause(); else play(); });
  function update() {
    var t = now();
    timeEl.textContent = "t = " + t.toFixed(3) + " s / " + D.t_end.toFixed(2) + " s";
    if (!dragging) slider.value = t;
    button.textContent = A.playing ? "pause" : "play";
    D.runs.forEach(function (run, r) {
      run.faults.forEach(function (f, i) {
        var el = document.getElementById("dsmc-f" + r + "-" + i);
        var on = active(f, t);
        el.className = on ? "fault on" : "fault";
        el.title = on ? "active" : "inactive";
      });
    });
  }
  function loop() { update(); requestAnimationFrame(loop); }
  requestAnimationFrame(loop);
  window.dsmc = { seek: seek, play: play, pause: pause, time: now, info: D, ready: true,
                  activeFaults: function () {
                    var t = now(), out = [];
                    D.runs.forEach(function (run) {
                      run.faults.forEach(function (f) { if (active(f, t)) out.push(f.label); });
                    });
                    return out;
                  } };
})();
"""
