"""Meshcat replays of finished simulations: live in a browser, or as one self-contained HTML file.

Public API (meshcat is imported only when one of these is used; the computational
core never imports this package):

* :func:`export_html` — write one HTML file that plays and scrubs the replay with
  no server and no network;
* :func:`replay_live` — stream the replay to a meshcat viewer (given, at a
  ``zmq_url``, or a new loopback-only server); call again with another prefix to
  compare results side by side;
* :class:`LoopbackMeshcatServer` — a meshcat server bound to 127.0.0.1 only (ZeroMQ
  and web), killed with its children on exit.

See ``docs/replay.md``.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["export_html", "replay_live", "LoopbackMeshcatServer", "MeshcatServerError"]


def _require_meshcat():
    try:
        import meshcat  # noqa: F401
    except ImportError as exc:
        raise ImportError(f"dsmc_pin.viz needs meshcat ({exc}); install it with `pip install meshcat`") from None


def export_html(result, path: str | os.PathLike, *, fps: float = 30, arm=None, **kwargs) -> Path:
    """Write one self-contained HTML replay of ``result`` (or a list of results) to ``path``.

    See :func:`dsmc_pin.viz.html.export_html` for the keyword arguments
    (``labels``, ``prefixes``, ``ghost``, ``title``).
    """
    _require_meshcat()
    from .html import export_html as _export

    return _export(result, path, fps=fps, arm=arm, **kwargs)


def replay_live(result, *, viewer=None, zmq_url: str | None = None, fps: float = 30, arm=None,
                open_browser: bool = False, prefix: str = "dsmc", **kwargs):
    """Stream a replay of ``result`` to a meshcat viewer and return that viewer.

    See :func:`dsmc_pin.viz.replay.replay_live` (``offset``, ``label``, ``ghost``, ``play``).
    """
    _require_meshcat()
    from .replay import replay_live as _live

    return _live(result, viewer=viewer, zmq_url=zmq_url, fps=fps, arm=arm, open_browser=open_browser,
                 prefix=prefix, **kwargs)


def __getattr__(name: str):
    if name in ("LoopbackMeshcatServer", "MeshcatServerError"):
        from . import server

        return getattr(server, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
