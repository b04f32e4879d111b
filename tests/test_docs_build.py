"""The documentation site builds with warnings as errors (``mkdocs build --strict``).

A broken cross-reference, a page missing from the nav, a docstring mkdocstrings cannot
parse or a module that no longer imports all fail this test.  It needs the ``docs``
extra (``pip install ".[docs]"``: mkdocs, mkdocstrings[python], mkdocs-material) and
skips, saying so, without it.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "mkdocs.yml"
NEEDED = {"mkdocs": "mkdocs", "mkdocstrings": "mkdocstrings", "mkdocstrings_handlers.python": "mkdocstrings-python",
          "material": "mkdocs-material"}


def _missing() -> list[str]:
    out = []
    for module, dist in NEEDED.items():
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:          # a parent package is missing
            found = False
        if not found:
            out.append(dist)
    return out


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path):
    if not CONFIG.is_file():
        pytest.skip(f"no mkdocs.yml at {CONFIG} (tests run outside the source tree)")
    missing = _missing()
    if missing:
        pytest.skip(f"documentation tools not installed ({', '.join(missing)}): pip install \".[docs]\"")
    site = tmp_path / "site"
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(CONFIG), "-d", str(site)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    # The guide and one page per API group, each with content rendered from the docstrings.
    assert (site / "index.html").is_file()
    for group, name in [("closed_loop", "simulate_batch"), ("controllers", "AdaptiveDSMC"), ("arms", "Arm"),
                        ("results", "SimulationResult"), ("campaigns", "run_campaign"), ("viz", "export_html"),
                        ("infrastructure", "DsmcError")]:
        page = site / "api" / group / "index.html"
        assert page.is_file(), f"API page {group} was not built"
        assert name in page.read_text(encoding="utf-8"), f"{name} is not documented on the {group} page"
