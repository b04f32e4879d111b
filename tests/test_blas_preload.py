"""dsmc_pin.blas: numba's BLAS probe answered by SciPy's cython_blas alone, without
importing scipy.linalg (and, through its array-API layer, numpy.f2py)."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("scipy")


def _child(code: str) -> str:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_numba_finds_blas_and_computes_with_it_without_scipy_linalg():
    out = _child("""
        import sys
        import numpy as np
        from dsmc_pin import blas
        assert blas.preload()
        assert blas.MODULE in sys.modules and "scipy.linalg" not in sys.modules
        import numba
        from numba.np import arraymath
        assert arraymath._HAVE_BLAS
        @numba.njit
        def product(a, b):
            return np.dot(a, b)
        rng = np.random.default_rng(3)
        a, b = rng.normal(size=(5, 4)), rng.normal(size=(4, 3))
        got = product(a, b)
        assert "scipy.linalg" not in sys.modules and "numpy.f2py" not in sys.modules
        assert np.allclose(got, a @ b, rtol=1e-13, atol=1e-13), (got, a @ b)
        import scipy.linalg
        from scipy.linalg import cython_blas
        assert cython_blas is sys.modules[blas.MODULE]
        assert np.allclose(scipy.linalg.solve(np.eye(3) * 2.0, np.ones(3)), 0.5)
        assert blas.preload()          # already there: nothing done
        print("ok")
    """)
    assert out.strip() == "ok"


def test_a_simulate_command_never_imports_scipy_linalg(tmp_path):
    """From the command line (``main()`` with no argv, as the ``dsmc-pin`` script)."""
    out = _child(f"""
        import sys
        from dsmc_pin import cli
        sys.argv = ["dsmc-pin", "simulate", "paper-fault", "--duration", "0.1", "--no-plots", "--out",
                    {str(tmp_path / "o")!r}]
        rc = cli.main()
        assert rc == 0
        print(sorted(m for m in ("scipy.linalg", "numpy.f2py", {"scipy.linalg.cython_blas"!r}) if m in sys.modules))
    """)
    assert out.strip().splitlines()[-1] == "['scipy.linalg.cython_blas']"


def test_a_call_with_argv_leaves_scipy_alone(tmp_path):
    """``main([...])`` (a test, a script, a notebook) does not preload: SciPy is imported
    the usual way if numba asks for it, and ``scipy.linalg.cython_blas`` is bound as an
    attribute (the preload leaves it unbound)."""
    out = _child(f"""
        import sys
        from dsmc_pin import cli
        rc = cli.main(["simulate", "paper-fault", "--duration", "0.1", "--no-plots", "--out", {str(tmp_path / "o")!r}])
        assert rc == 0
        import scipy.linalg
        import scipy.linalg.cython_blas
        assert scipy.linalg.cython_blas is sys.modules["scipy.linalg.cython_blas"]
        print("ok")
    """)
    assert out.strip().splitlines()[-1] == "ok"
