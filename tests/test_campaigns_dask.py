"""Campaigns on a real Dask cluster on 127.0.0.1: a scheduler and two worker processes.

Each test starts ``dask scheduler`` and ``dask worker`` (one process, one thread each,
``DSMC_PIN_THREADS=1``, no nanny so that a killed worker stays dead) and stops them all
in the fixture's teardown.  One test runs the TLS set-up of docs/campaigns.md, with
certificates made by ``openssl`` for the test.
"""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import default_sigint

pytest.importorskip("distributed")

from dsmc_pin.campaigns import load_campaign, read_results, read_table, run_campaign
from dsmc_pin.campaigns.store import deterministic_view
from dsmc_pin.cli import main

# Each test starts a Dask scheduler and workers (5 to 17 s each on 2 cores): slow.
pytestmark = [pytest.mark.cluster, pytest.mark.slow]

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
    def __init__(self, tmp: Path, n_workers: int = 2, tls: Path | None = None):
        self.procs: list[subprocess.Popen] = []
        self.workers: dict[str, subprocess.Popen] = {}
        port = _free_port()
        self.address = f"{'tls' if tls else 'tcp'}://127.0.0.1:{port}"
        self.logs = tmp
        self.tls = tls
        extra = ["--protocol", "tls", *self._tls_args("scheduler")] if tls else []
        self._start("scheduler", _dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
                                       *extra))
        for i in range(n_workers):
            self.add_worker(f"w{i}")

    def _tls_args(self, who):
        if self.tls is None:
            return []
        return ["--tls-ca-file", str(self.tls / "ca.pem"), "--tls-cert", str(self.tls / f"{who}.pem"),
                "--tls-key", str(self.tls / f"{who}-key.pem")]

    def _start(self, name, cmd):
        log = open(self.logs / f"{name}.log", "w")
        p = subprocess.Popen(cmd, env=_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                             preexec_fn=default_sigint)
        self.procs.append(p)
        return p

    def add_worker(self, name):
        port = _free_port()
        p = self._start(name, _dask("worker", self.address, "--host", "127.0.0.1", "--worker-port", str(port),
                                    "--nworkers", "1", "--nthreads", "1", "--no-nanny", "--no-dashboard",
                                    "--name", name, *self._tls_args("worker")))
        self.workers[f"{'tls' if self.tls else 'tcp'}://127.0.0.1:{port}"] = p

    def wait(self, n: int, timeout: float = 60.0):
        from distributed import Client
        from distributed.security import Security

        security = None if self.tls is None else Security(
            tls_ca_file=str(self.tls / "ca.pem"), tls_client_cert=str(self.tls / "client.pem"),
            tls_client_key=str(self.tls / "client-key.pem"), require_encryption=True)
        with Client(self.address, timeout=timeout, security=security) as c:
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


def _cluster(tmp: Path, n_workers: int = 2, tls: Path | None = None):
    c = Cluster(tmp, n_workers, tls)
    try:
        c.wait(n_workers)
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
        assert run.complete and run.ran == 16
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
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                preexec_fn=default_sigint)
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
        _, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert killed is not None, "the campaign ended before a busy worker could be killed"
    assert proc.returncode == 0, stderr + fresh_cluster.log_text()
    assert fresh_cluster.workers[killed].wait(10) == -signal.SIGKILL
    rows = read_table(out / "results.csv")
    assert len(rows) == 16 and {r["outcome"] for r in rows} == {"ok"}
    assert deterministic_view(rows) == local_table


def _certificates(folder: Path) -> Path:
    """A CA and certificates for scheduler, worker and client (127.0.0.1), by openssl."""
    def ssl(*args):
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", "1",
        "-subj", "/CN=dsmc-pin test CA")
    (folder / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for who in ("scheduler", "worker", "client"):
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{who}-key.pem", "-out", f"{who}.csr",
            "-subj", f"/CN={who}")
        ssl("x509", "-req", "-in", f"{who}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
            "-out", f"{who}.pem", "-days", "1", "-extfile", "ext.cnf")
    return folder


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make test certificates")
def test_tls_cluster_as_documented(tmp_path):
    """docs/campaigns.md: a tls:// scheduler, the client's certificate in the Dask
    configuration (environment variables); without it, a clear refusal."""
    small = tmp_path / "small.toml"
    small.write_text('name = "small"\n[base]\nscenario = "paper-fault-free"\nduration = 3.0\ndt = 0.002\n'
                     '[fault]\ntype = ["stuck", "bias"]\njoint = 1\nonset = 2.5\nbias = 5.0\n'
                     '[run]\nchunk_size = 1\n[output]\nplots = false\n')
    assert run_campaign(load_campaign(small), tmp_path / "local", workers=0, progress=False, summary=False).complete
    local = deterministic_view(read_table(tmp_path / "local" / "results.csv"))
    assert len(local) == 2
    certs = tmp_path / "certs"
    certs.mkdir()
    _certificates(certs)
    (tmp_path / "logs").mkdir()
    gen = _cluster(tmp_path / "logs", n_workers=1, tls=certs)
    cluster = next(gen)
    try:
        cmd = [sys.executable, "-m", "dsmc_pin.cli", "campaign", str(small), "--scheduler", cluster.address,
               "--no-progress"]
        plain = subprocess.run(cmd + ["--out", str(tmp_path / "plain")], env=_env(), capture_output=True,
                               text=True, timeout=120, check=False)
        assert plain.returncode == 2 and "a tls:// scheduler needs the client's certificate" in plain.stderr, \
            plain.stderr
        assert "Traceback" not in plain.stderr
        env = {**_env(), "DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION": "True",
               "DASK_DISTRIBUTED__COMM__TLS__CA_FILE": str(certs / "ca.pem"),
               "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT": str(certs / "client.pem"),
               "DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY": str(certs / "client-key.pem")}
        out = tmp_path / "tls"
        done = subprocess.run(cmd + ["--out", str(out)], env=env, capture_output=True, text=True, timeout=180,
                              check=False)
        assert done.returncode == 0, done.stderr + cluster.log_text()
        assert f"Dask cluster {cluster.address}" in done.stdout
        assert deterministic_view(read_table(out / "results.csv")) == local
    finally:
        gen.close()
