"""Campaigns on a real Dask cluster on 127.0.0.1: a scheduler and two worker processes.

Each test starts ``dask scheduler`` and ``dask worker`` (one process, one thread each,
``DSMC_PIN_THREADS=1``, no nanny so that a killed worker stays dead) and stops them all
in the fixture's teardown.
"""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from dsmc_pin.campaigns import load_campaign, read_results, read_table, run_campaign  # noqa: E402
from dsmc_pin.campaigns.store import deterministic_view  # noqa: E402
from dsmc_pin.cli import main  # noqa: E402

pytestmark = pytest.mark.cluster

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "campaigns" / "smoke.toml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["DSMC_PIN_THREADS"] = "1"
    env["OMP_NUM_THREADS"] = "1"
    return env


def _dask(*args):
    exe = Path(sys.executable).with_name("dask")
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "distributed.cli.dask_" + args[0],
                                                   *args[1:]]


class Cluster:
    def __init__(self, tmp: Path, n_workers: int = 2):
        self.procs: list[subprocess.Popen] = []
        self.workers: dict[str, subprocess.Popen] = {}
        port = _free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        self.logs = tmp
        self._start("scheduler", _dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"))
        for i in range(n_workers):
            self.add_worker(f"w{i}")

    def _start(self, name, cmd):
        log = open(self.logs / f"{name}.log", "w")
        p = subprocess.Popen(cmd, env=_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        return p

    def add_worker(self, name):
        port = _free_port()
        p = self._start(name, _dask("worker", self.address, "--host", "127.0.0.1", "--worker-port", str(port),
                                    "--nworkers", "1", "--nthreads", "1", "--no-nanny", "--no-dashboard",
                                    "--name", name))
        self.workers[f"tcp://127.0.0.1:{port}"] = p

    def wait(self, n: int, timeout: float = 60.0):
        from distributed import Client

        with Client(self.address, timeout=timeout) as c:
            c.wait_for_workers(n, timeout=timeout)

    def stop(self):
        # Workers first (while the scheduler can still say goodbye), then the scheduler.
        workers, scheduler = self.procs[1:], self.procs[:1]
        for group in (workers, scheduler):
            for p in group:
                if p.poll() is None:
                    try:
                        os.killpg(p.pid, signal.SIGTERM)
                    except ProcessLookupError:
                        pass
            deadline = time.time() + 3
            for p in group:
                try:
                    p.wait(max(0.1, deadline - time.time()))
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()

    def log_text(self):
        return "\n".join(f"--- {f.name}\n{f.read_text()[-3000:]}" for f in sorted(self.logs.glob("*.log")))


def _cluster(tmp: Path):
    c = Cluster(tmp)
    try:
        c.wait(2)
        yield c
    finally:
        c.stop()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Shared by the tests that leave it intact."""
    yield from _cluster(tmp_path_factory.mktemp("cluster-logs"))


@pytest.fixture
def fresh_cluster(tmp_path):
    """For the test that kills one of its workers."""
    (tmp_path / "logs").mkdir()
    yield from _cluster(tmp_path / "logs")


@pytest.fixture(scope="module")
def local_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    assert run_campaign(load_campaign(SMOKE), out, workers=0, progress=False, summary=False).complete
    return deterministic_view(read_table(out / "results.csv"))


def test_dask_campaign_gives_the_local_table(cluster, local_table, tmp_path, capsys):
    out = tmp_path / "dask"
    rc = main(["campaign", str(SMOKE), "--out", str(out), "--scheduler", cluster.address, "--no-progress"])
    assert rc == 0, capsys.readouterr().err + cluster.log_text()
    assert "Dask cluster" in capsys.readouterr().out
    assert deterministic_view(read_table(out / "results.csv")) == local_table
    workers = {r["worker"] for r in read_results(out).values()}
    assert len(workers) == 2, workers        # both workers took chunks


def test_python_api_with_a_client_and_resume(cluster, local_table, tmp_path):
    from distributed import Client

    out = tmp_path / "client"
    with Client(cluster.address) as client:
        run = run_campaign(load_campaign(SMOKE), out, client=client, progress=False, summary=False)
        assert run.complete and run.ran == 14
        assert client.status == "running"      # a client passed in is not closed
        again = run_campaign(load_campaign(SMOKE), out, client=client, progress=False, summary=False)
        assert again.ran == 0
    assert deterministic_view(read_table(out / "results.csv")) == local_table


def test_killed_dask_worker_loses_nothing(fresh_cluster, local_table, tmp_path):
    from distributed import Client

    out = tmp_path / "killed"
    path = tmp_path / "smoke.toml"   # same scenarios, no plots
    path.write_text(SMOKE.read_text().replace("[output]\n", "[output]\nplots = false\n"))
    env = _env()
    proc = subprocess.Popen([sys.executable, "-m", "dsmc_pin.cli", "campaign", str(path), "--out", str(out),
                             "--scheduler", fresh_cluster.address, "--no-progress"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    killed = None
    try:
        with Client(fresh_cluster.address) as client:
            t0 = time.time()
            while killed is None and time.time() - t0 < 120 and proc.poll() is None:
                busy = [w for w, keys in client.processing().items() if keys and w in fresh_cluster.workers]
                done = (out / "results.jsonl").read_bytes().count(b"\n") if (out / "results.jsonl").exists() else 0
                if busy and done >= 1:
                    killed = busy[0]
                    os.kill(fresh_cluster.workers[killed].pid, signal.SIGKILL)   # mid-chunk, no goodbye
                time.sleep(0.02)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert killed is not None, "the campaign ended before a busy worker could be killed"
    assert proc.returncode == 0, stderr + fresh_cluster.log_text()
    assert fresh_cluster.workers[killed].wait(10) == -signal.SIGKILL
    rows = read_table(out / "results.csv")
    assert len(rows) == 14 and {r["outcome"] for r in rows} == {"ok"}
    assert deterministic_view(rows) == local_table
