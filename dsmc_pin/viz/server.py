"""A meshcat server that listens on the loopback interface only, started and stopped by us.

meshcat-python's own server (``meshcat-server``, or what ``meshcat.Visualizer()``
starts) binds its ZeroMQ socket to 127.0.0.1 but its web server to *every*
interface: ``ZMQWebSocketBridge`` calls ``tornado.web.Application.listen(port)``
without an address, and neither the command line nor ``start_zmq_server_as_subprocess``
can pass one (meshcat 0.3.2).  Anyone on the network could then watch the scene
and open a websocket to it.

:class:`LoopbackMeshcatServer` therefore runs a small child Python process that
subclasses the bridge so that the web server listens on 127.0.0.1 too, on ports
the OS picks (no clash with a meshcat server already on 6000/7000).  The child is
started in its own session and is killed with its whole process group when the
context exits, when :meth:`close` is called, at interpreter exit, or when its
parent dies (it watches its parent's pid), so no process or listening port is left
behind.

Example
-------
>>> with LoopbackMeshcatServer() as server:          # doctest: +SKIP
...     vis = server.visualizer()
...     print(server.web_url)                         # http://127.0.0.1:PORT/static/
"""

from __future__ import annotations

import atexit
import contextlib
import io
import os
import select
import signal
import subprocess
import sys
import time

from ..errors import ViewerError

__all__ = ["LoopbackMeshcatServer", "MeshcatServerError", "LOOPBACK"]

#: The only address the servers started here listen on.
LOOPBACK = "127.0.0.1"

_START_TIMEOUT_S = 20.0


MeshcatServerError = ViewerError  # the package-wide name lives in dsmc_pin.errors


# Run in the child with ``python -c``: it imports only meshcat and tornado (not
# dsmc_pin, not pinocchio), so it starts in well under a second.
_CHILD_CODE = r"""
import os, sys, threading, time
import tornado.web
import zmq
from meshcat.servers import zmqserver as zs

HOST = sys.argv[1]
PARENT = int(sys.argv[2])


class LoopbackApplication(tornado.web.Application):
    # tornado's listen(port, address="") binds every interface: force the loopback.
    def listen(self, port, address=None, **kwargs):
        self.http_server = super().listen(port, address=HOST, **kwargs)
        return self.http_server


def check_host(handler):
    # Refuse requests whose Host is not the loopback: a page from another site whose
    # DNS name was re-pointed at 127.0.0.1 (DNS rebinding) must not read the scene.
    if handler.request.host_name not in ("127.0.0.1", "localhost"):
        raise tornado.web.HTTPError(403)


class StaticHandler(zs.StaticFileHandlerNoCache):
    def prepare(self):
        check_host(self)


class SocketHandler(zs.WebSocketHandler):
    def prepare(self):
        check_host(self)


class LoopbackBridge(zs.ZMQWebSocketBridge):
    def make_app(self):
        return LoopbackApplication([
            (r"/static/(.*)", StaticHandler, {"path": zs.VIEWER_ROOT, "default_filename": zs.VIEWER_HTML}),
            (r"/", SocketHandler, {"bridge": self}),
        ])

    def setup_zmq(self, url):
        sock, stream, _ = super().setup_zmq(url)
        return sock, stream, sock.getsockopt(zmq.LAST_ENDPOINT).decode()


def watch_parent():
    # Exit when the process that started us is gone (re-parented).
    while True:
        if os.getppid() != PARENT:
            os._exit(0)
        time.sleep(0.5)


threading.Thread(target=watch_parent, daemon=True).start()
bridge = LoopbackBridge(zmq_url="tcp://%s:*" % HOST, host=HOST, port=0)
port = bridge.app.http_server._sockets[next(iter(bridge.app.http_server._sockets))].getsockname()[1]
bridge.fileserver_port = port
bridge.web_url = "http://%s:%d/static/" % (HOST, port)
print("zmq_url=" + bridge.zmq_url, flush=True)
print("web_url=" + bridge.web_url, flush=True)
devnull = open(os.devnull, "w")
sys.stdout = sys.stderr = devnull
os.dup2(devnull.fileno(), 1)
os.dup2(devnull.fileno(), 2)
bridge.run()
"""


class LoopbackMeshcatServer:
    """A meshcat server (ZeroMQ + web) bound to 127.0.0.1 only, owned by this object.

    Attributes (after :meth:`start`)
    ----------
    zmq_url : str        e.g. ``tcp://127.0.0.1:41234`` (for ``meshcat.Visualizer(zmq_url)``).
    web_url : str        e.g. ``http://127.0.0.1:41235/static/`` (open it in a browser).
    pid : int            the child process id.
    ports : tuple[int, int]  (zmq port, web port).
    """

    def __init__(self):
        self._proc: subprocess.Popen | None = None
        self.zmq_url: str | None = None
        self.web_url: str | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> LoopbackMeshcatServer:
        if self._proc is not None:
            return self
        try:
            import meshcat  # noqa: F401  (fail here, with a hint, not in the child)
        except ImportError as exc:
            raise MeshcatServerError(f"meshcat is not installed ({exc}); pip install meshcat") from None
        env = dict(os.environ)
        # The child must find the same meshcat as we do.
        # (No empty entry: that would put the working directory on the child's path.)
        paths = [p for p in sys.path if p] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
        self._proc = subprocess.Popen(
            [sys.executable, "-u", "-c", _CHILD_CODE, LOOPBACK, str(os.getpid())],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            env=env, start_new_session=True)
        atexit.register(self.close)
        try:
            lines = self._read_handshake()
        except BaseException:
            self.close()
            raise
        self.zmq_url = lines["zmq_url"]
        self.web_url = lines["web_url"]
        return self

    def _read_handshake(self) -> dict[str, str]:
        proc = self._proc
        # start() made the child with both pipes.
        assert proc is not None and proc.stdout is not None and proc.stderr is not None
        stdout, stderr = proc.stdout, proc.stderr
        deadline = time.monotonic() + _START_TIMEOUT_S
        out: dict[str, str] = {}
        buf = b""
        while len(out) < 2:
            left = deadline - time.monotonic()
            if left <= 0:
                raise MeshcatServerError(f"the meshcat server did not start within {_START_TIMEOUT_S:g} s")
            ready, _, _ = select.select([stdout], [], [], min(left, 0.2))
            if ready:
                chunk = os.read(stdout.fileno(), 4096)
                if not chunk:
                    err = stderr.read().decode(errors="replace") if proc.poll() is not None else ""
                    raise MeshcatServerError(f"the meshcat server exited during start-up "
                                             f"(code {proc.poll()}): {err.strip()[-2000:]}")
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    key, _, value = line.decode().strip().partition("=")
                    if key in ("zmq_url", "web_url"):
                        out[key] = value
            elif proc.poll() is not None:
                err = stderr.read().decode(errors="replace")
                raise MeshcatServerError(f"the meshcat server exited during start-up (code {proc.returncode}): "
                                         f"{err.strip()[-2000:]}")
        stdout.close()
        stderr.close()
        return out

    def close(self) -> None:
        """Kill the server and its process group, and wait for it (idempotent)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        atexit.unregister(self.close)
        for sig, wait_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            if proc.poll() is not None:
                break
            try:
                os.killpg(proc.pid, sig)  # start_new_session=True: its group id is its pid
            except ProcessLookupError:
                break
            try:
                proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                continue
        for fh in (proc.stdout, proc.stderr):
            if fh is not None and not fh.closed:
                fh.close()

    stop = close

    def __enter__(self) -> LoopbackMeshcatServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------ info
    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def ports(self) -> tuple[int, int]:
        if self.zmq_url is None or self.web_url is None:
            raise MeshcatServerError("the server is not started")
        return int(self.zmq_url.rsplit(":", 1)[1]), int(self.web_url.rstrip("/").split("/")[2].rsplit(":", 1)[1])

    def visualizer(self):
        """A ``meshcat.Visualizer`` connected to this server."""
        if not self.running or self.zmq_url is None:
            raise MeshcatServerError("the server is not running; use it inside `with` or call start()")
        return connect_visualizer(self.zmq_url, server=self)

    def __repr__(self) -> str:
        state = f"zmq={self.zmq_url}, web={self.web_url}" if self.running else "stopped"
        return f"LoopbackMeshcatServer({state})"


def probe_zmq_url(zmq_url: str, timeout_s: float = 3.0) -> str:
    """Ask the meshcat server at ``zmq_url`` for its web URL; raise if it does not answer.

    meshcat's own client blocks forever on a URL nobody serves; this fails after
    ``timeout_s`` seconds with :class:`MeshcatServerError` instead.
    """
    import zmq

    ctx: zmq.Context = zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, int(timeout_s * 1000))
    sock.setsockopt(zmq.SNDTIMEO, int(timeout_s * 1000))
    try:
        sock.connect(zmq_url)
        sock.send(b"url")
        return sock.recv().decode()
    except zmq.error.Again:
        raise MeshcatServerError(f"no meshcat server answered on {zmq_url!r} within {timeout_s:g} s "
                                 "(start one, or omit zmq_url to start a loopback server)") from None
    except zmq.error.ZMQError as exc:
        raise MeshcatServerError(f"cannot connect to a meshcat server at {zmq_url!r}: {exc}") from None
    finally:
        sock.close()


def connect_visualizer(zmq_url: str, *, server: LoopbackMeshcatServer | None = None):
    """A ``meshcat.Visualizer`` on the server at ``zmq_url``, checked to answer first.

    The server object (if any) is kept on the window (``vis.window.server``) so it
    lives as long as the visualizer.
    """
    import meshcat

    probe_zmq_url(zmq_url)
    # meshcat prints the URL itself; replay_live prints it once, with what it replays.
    with contextlib.redirect_stdout(io.StringIO()):
        vis = meshcat.Visualizer(zmq_url=zmq_url)
    vis.window.server = server
    return vis
