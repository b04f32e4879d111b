"""Compiled kernels (dsmc_pin.jit.kernel) are cached on disk across processes, also when
the package and the user's code sit in read-only folders (a system site-packages).

The package source is copied to a temporary folder and made read-only (chmod -R a-w),
beside a read-only folder of user code; two fresh interpreters import ``dsmc_pin`` from
the copy (PYTHONPATH), with HOME and XDG_CACHE_HOME in a temporary folder and
NUMBA_CACHE_DIR unset, compile and call a kernel of the user's module and one inside the
package, and print numba's dispatcher statistics.  The first process compiles (a cache
miss, no hit); the second loads the machine code (a hit, no miss); the cache files are
in the user cache folder ($XDG_CACHE_HOME/numba), none in the read-only trees.

When the tests run as root, file modes do not bind (CAP_DAC_OVERRIDE); the children
then run without that capability (and without CAP_DAC_READ_SEARCH and CAP_FOWNER), so
"read-only" means what it means for a user.  Each child checks that it cannot write
into the read-only trees, so the test never passes on a writable tree.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import dsmc_pin

PACKAGE = Path(dsmc_pin.__file__).resolve().parent
ROOT = PACKAGE.parent

KERNELS = '''
import numpy as np

from dsmc_pin.jit import kernel


@kernel
def pd(e, ed, kp, kd, out):
    """out = -kp e - kd ed on (B, n) arrays, with explicit loops (a kernel allocates nothing)."""
    for i in range(e.shape[0]):
        for j in range(e.shape[1]):
            out[i, j] = -kp * e[i, j] - kd * ed[i, j]
'''

CHILD = '''
import json, os, sys
import numpy as np
import dsmc_pin
from dsmc_pin.jit import kernel  # noqa: F401  (the one numba configuration)
import user_kernels
from dsmc_pin import _probe_kernels as package_kernels

e = np.arange(6.0).reshape(3, 2)
ed = np.linspace(-1.0, 1.0, 6).reshape(3, 2)
report = {"dsmc_pin": dsmc_pin.__file__, "results": {}, "stats": {}, "writable": {}}
for name, mod in (("user", user_kernels), ("package", package_kernels)):
    out = np.empty_like(e)
    mod.pd(e, ed, 2.0, 3.0, out)
    report["results"][name] = out.tolist()
    s = mod.pd.stats
    report["stats"][name] = {"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()),
                             "path": s.cache_path}
for name, folder in (("user", os.path.dirname(user_kernels.__file__)),
                     ("package", os.path.dirname(dsmc_pin.__file__))):
    try:
        with open(os.path.join(folder, "probe-write.tmp"), "w"):
            pass
        report["writable"][name] = True
    except OSError:
        report["writable"][name] = False
print(json.dumps(report))
'''

ENGINE_CHILD = '''
import json, sys
from numba.core.dispatcher import Dispatcher
import dsmc_pin
from dsmc_pin.scenarios import builtin_scenario

controller = sys.argv[1] if len(sys.argv) > 1 else "dsmc"
r = builtin_scenario("paper-fault", duration=0.02, controller={"name": controller},
                     faults=[{"type": "loss", "joint": "joint2", "onset": 0.01, "factor": 0.5}]).run()
kernels = {}
def seen(name, fn):
    if isinstance(fn, Dispatcher) and fn.signatures:
        s = fn.stats
        kernels[name] = {"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()),
                         "path": s.cache_path}
for name, mod in list(sys.modules.items()):
    if name != "dsmc_pin" and not name.startswith("dsmc_pin."):
        continue
    for attr, fn in list(vars(mod).items()):
        if isinstance(fn, Dispatcher) and fn.py_func.__module__ == name:
            seen(name + "." + attr, fn)
from dsmc_pin import loop
for fn in loop._BOUND.values():                # the loop's kernels, bound to this run's stages
    for f in (fn if isinstance(fn, tuple) else (fn,)):
        seen("dsmc_pin.loop." + f.py_func.__name__.split("_")[0] + ":" + f.py_func.__name__, f)
from dsmc_pin import native
print(json.dumps({"dsmc_pin": dsmc_pin.__file__, "q": r.q[-1].tolist() if len(r.q) else [], "kernels": kernels,
                  "native": native.STATUS}))
'''

# Linux capability numbers (linux/capability.h) and prctl(PR_CAPBSET_DROP).
_CAP_DAC_OVERRIDE, _CAP_DAC_READ_SEARCH, _CAP_FOWNER, _PR_CAPBSET_DROP = 1, 2, 3, 24


def _drop_file_capabilities() -> None:
    """preexec_fn for root: drop the capabilities that override file modes from the
    bounding set, so that the exec'd interpreter runs without them."""
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (_CAP_DAC_OVERRIDE, _CAP_DAC_READ_SEARCH, _CAP_FOWNER):
        if libc.prctl(_PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), f"prctl(PR_CAPBSET_DROP, {cap})")


def _set_writable(root: Path, writable: bool) -> None:
    """chmod -R a-w (writable=False) or u+w (True)."""
    for path in [root, *root.rglob("*")]:
        if path.is_symlink():
            continue
        mode = path.stat().st_mode
        path.chmod(mode | stat.S_IWUSR if writable else mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


@pytest.fixture
def readonly_trees(tmp_path):
    """(site, user, env): a read-only copy of the package, a read-only folder with the
    user's kernel module, and the children's environment."""
    site, user, home = tmp_path / "site", tmp_path / "user", tmp_path / "home"
    shutil.copytree(PACKAGE, site / "dsmc_pin", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    # the bundled URDF, where an installed wheel has it (the data package dsmc_pin.urdf_data)
    if not (site / "dsmc_pin" / "urdf_data").is_dir():   # a source tree (an installed wheel has it)
        shutil.copytree(ROOT / "urdf", site / "dsmc_pin" / "urdf_data")
    (site / "dsmc_pin" / "_probe_kernels.py").write_text(KERNELS, encoding="utf-8")
    user.mkdir()
    (user / "user_kernels.py").write_text(KERNELS, encoding="utf-8")
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(PYTHONPATH=os.pathsep.join([str(user), str(site)]), HOME=str(home),
               XDG_CACHE_HOME=str(home / ".cache"), PYTHONDONTWRITEBYTECODE="1")
    _set_writable(site, False)
    _set_writable(user, False)
    try:
        yield site, user, env
    finally:
        _set_writable(site, True)      # so that pytest can remove tmp_path
        _set_writable(user, True)


def run_child(env: dict, code: str = CHILD, *args: str, drop: bool = True) -> dict:
    preexec = _drop_file_capabilities if os.geteuid() == 0 and drop else None
    try:
        proc = subprocess.run([sys.executable, "-c", code, *args], env=env, cwd=env["HOME"], capture_output=True,
                              text=True, timeout=900, preexec_fn=preexec)
    except subprocess.SubprocessError as exc:       # the capability could not be dropped
        pytest.skip(f"cannot run a child without CAP_DAC_OVERRIDE: {exc}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


LINUX_ONLY = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="user cache folder and capabilities: Linux")


@pytest.mark.slow
@LINUX_ONLY
def test_kernels_are_cached_across_processes_from_read_only_trees(readonly_trees):
    site, user, env = readonly_trees
    cache = Path(env["XDG_CACHE_HOME"]) / "numba"
    e = np.arange(6.0).reshape(3, 2)
    ed = np.linspace(-1.0, 1.0, 6).reshape(3, 2)
    expected = -2.0 * e - 3.0 * ed

    first = run_child(env)
    assert Path(first["dsmc_pin"]).resolve().is_relative_to(site.resolve())   # the copy, not the checkout
    assert first["writable"] == {"user": False, "package": False}              # really read-only
    for name in ("user", "package"):
        np.testing.assert_allclose(first["results"][name], expected, rtol=0, atol=1e-15)
        assert first["stats"][name]["misses"] >= 1 and first["stats"][name]["hits"] == 0, first["stats"]
        assert Path(first["stats"][name]["path"]).resolve().is_relative_to(cache.resolve()), first["stats"]
    index = sorted(cache.rglob("*.nbi"))
    assert len(index) == 2, index                      # one index per module, in the user cache
    assert sorted(cache.rglob("*.nbc")), "no machine code was written"
    for tree in (site, user):
        assert not list(tree.rglob("*.nbi")) and not list(tree.rglob("*.nbc")), tree

    second = run_child(env)
    for name in ("user", "package"):
        np.testing.assert_allclose(second["results"][name], expected, rtol=0, atol=1e-15)
        assert second["stats"][name]["hits"] >= 1 and second["stats"][name]["misses"] == 0, second["stats"]
    assert sorted(cache.rglob("*.nbi")) == index      # loaded, not rewritten elsewhere


@LINUX_ONLY
@pytest.mark.slow
def test_the_engines_kernels_are_cached_from_a_read_only_package(readonly_trees):
    """The package's own kernels, compiled by a short paper run (the default controller,
    the RK4 integrator, faults, recording and metrics): the first process compiles every
    kernel it uses (misses, no hits), the second loads every kernel it calls from the user
    cache (hits, no miss), and both give the same trajectory bit for bit."""
    site, _, env = readonly_trees
    cache = Path(env["XDG_CACHE_HOME"]) / "numba"
    first = run_child(env, ENGINE_CHILD)
    assert Path(first["dsmc_pin"]).resolve().is_relative_to(site.resolve())
    kernels = first["kernels"]
    assert len(kernels) >= 3, kernels          # the closed loop runs on compiled kernels
    # the copy holds the native bridge when this tree does: then the compiled loop and the
    # kernels that call Pinocchio through it (by symbol name) are cached too
    from dsmc_pin import native

    assert first["native"] == native.STATUS
    blocks = [k for k in kernels if k.startswith("dsmc_pin.loop.block:")]
    assert blocks, sorted(kernels)             # the run took the compiled loop, bound to the DSMC
    for name, s in kernels.items():
        assert s["misses"] >= 1 and s["hits"] == 0, (name, s)
        assert Path(s["path"]).resolve().is_relative_to(cache.resolve()), (name, s)
    assert not list(site.rglob("*.nbi")) and not list(site.rglob("*.nbc"))
    second = run_child(env, ENGINE_CHILD)
    # Kernels that only other kernels call (compiled into their callers) are compiled in
    # the first process and not needed in the second, which loads the callers: the second
    # process compiles nothing at all.
    assert set(second["kernels"]) <= set(kernels), second["kernels"]
    assert [k for k in second["kernels"] if k.startswith("dsmc_pin.loop.block:")] == blocks, second["kernels"]
    for name, s in second["kernels"].items():
        assert s["hits"] >= 1 and s["misses"] == 0, (name, s)
    assert second["q"] == first["q"]


@pytest.mark.slow
def test_an_edited_kernel_in_another_module_recompiles_what_inlines_it(tmp_path):
    """numba's own cache would keep the compiled loop of a run after an edit of a kernel
    it inlines from another module (its stamp is the defining file's): here the loop
    (loop.py, bound to ctc-pid) inlines finite_row of watch.py.  Editing finite_row in a
    copy of the package (every row then reads as non-finite: the run retires at once)
    must change the next run: every kernel carries a hash of the package's kernel
    sources (dsmc_pin/jit.py)."""
    site, home = tmp_path / "site", tmp_path / "home"
    shutil.copytree(PACKAGE, site / "dsmc_pin", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    if not (site / "dsmc_pin" / "urdf_data").is_dir():
        shutil.copytree(ROOT / "urdf", site / "dsmc_pin" / "urdf_data")
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(PYTHONPATH=str(site), HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"),
               PYTHONDONTWRITEBYTECODE="1")
    first = run_child(env, ENGINE_CHILD, "ctc-pid", drop=False)
    again = run_child(env, ENGINE_CHILD, "ctc-pid", drop=False)
    assert again["q"] == first["q"]
    block = [k for k in again["kernels"] if k.startswith("dsmc_pin.loop.block:")]
    assert block and all(again["kernels"][k]["hits"] >= 1 and not again["kernels"][k]["misses"] for k in block)
    source = site / "dsmc_pin" / "watch.py"
    text = source.read_text(encoding="utf-8")
    edited = text.replace("            return False\n    return True", "            return False\n    return False", 1)
    assert edited != text, "the edit did not apply"
    source.write_text(edited, encoding="utf-8")
    after = run_child(env, ENGINE_CHILD, "ctc-pid", drop=False)
    assert after["q"] != first["q"], "the loop ran the stale machine code of the old clip_scalar"
    assert all(after["kernels"][k]["misses"] >= 1 for k in block if k in after["kernels"]), after["kernels"]
