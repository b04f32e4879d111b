"""The MuJoCo comparison script (scripts/mujoco_loop.py) is a plain MuJoCo + numpy script:
it is the yardstick of issue 21's whole-process comparison (benchmark (b)), so it must
not pay for dsmc_pin or numba.  Its copies of the engine's constants (the ctc-pid
gains, the slow factor, the bundled URDF) agree with the package's.

MuJoCo is a benchmark extra: the module is skipped without it.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import load_script

from dsmc_pin.controllers.pid import PIDParams, slow_factor
from dsmc_pin.urdf import paper_urdf_path

pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "mujoco_loop.py"

loop = load_script("mujoco_loop")


def test_gains_and_slow_factor_are_the_engines():
    """K_p, K_d, K_i are PIDParams' defaults, and (b, c) is slow_factor's, bit for bit."""
    p = PIDParams()
    assert (loop.KP, loop.KD, loop.KI) == tuple(float(np.atleast_1d(x)[0]) for x in (p.kp, p.kd, p.ki))
    b, c = slow_factor(loop.KP, loop.KD, loop.KI)
    assert loop.slow_factor(loop.KP, loop.KD, loop.KI) == (float(b), float(c))
    # and the rule on other gains: three distinct real poles, a complex pair, ki = 0
    for kp, kd, ki in ((11.0, 6.0, 6.0), (30.0, 12.0, 40.0), (544.0, 46.0, 0.0)):
        b, c = slow_factor(kp, kd, ki)
        assert loop.slow_factor(kp, kd, ki) == (float(b), float(c)), (kp, kd, ki)


def test_urdf_is_the_bundled_one():
    """The script's URDF (found from its own location, the repository's ``urdf/``) is the
    package's paper_urdf_path(), byte for byte: the same file in an editable install, the
    installed package's copy of it otherwise (``pip install .``, as .ci/run does)."""
    assert loop.PAPER_URDF.is_file()
    assert loop.PAPER_URDF.read_bytes() == paper_urdf_path().read_bytes()


def test_script_imports_neither_dsmc_pin_nor_numba(tmp_path):
    """``python -X importtime scripts/mujoco_loop.py``, the process benchmark (b) times,
    with dsmc_pin importable (this checkout on PYTHONPATH, as the benchmark runs it):
    no dsmc_pin or numba module is imported, while numpy and mujoco are (the check
    sees the imports)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-X", "importtime", str(SCRIPT)], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "MuJoCo + numpy ctc-pid, 40 s at 1 ms" in proc.stdout
    imported = {ln.split("|")[2].strip() for ln in proc.stderr.splitlines()
                if ln.startswith("import time:") and ln.count("|") == 2 and ln.split("|")[1].strip().isdigit()}
    assert {"numpy", "mujoco"} <= imported
    bad = sorted(m for m in imported if m.split(".")[0] in ("dsmc_pin", "numba"))
    assert not bad, bad
