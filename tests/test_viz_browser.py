"""The exported replay page in a real browser: headless Chromium (/usr/bin/chromium) via Playwright.

Checks that the page works from disk with the network cut off, logs no errors,
draws the arm (pixels that differ from the same view with the scene hidden),
moves when the animation clock moves, and turns the faulted link red only after
the fault's onset.  Run with ``pytest -m browser``; skipped when Chromium or the
``playwright`` package is missing (``playwright install`` is not needed: the
system Chromium is used).
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.browser

CHROMIUM = os.environ.get("DSMC_PIN_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--use-gl=angle", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader"]
VIEWPORT = {"width": 960, "height": 640}


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium, or set DSMC_PIN_CHROMIUM)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (no `playwright install`)")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS, timeout=30_000)
        yield b
        b.close()


class Page:
    """A loaded replay page with the network blocked and console errors collected."""

    def __init__(self, browser, path: Path):
        self.errors: list[str] = []
        self.blocked: list[str] = []
        self.page = browser.new_page(viewport=VIEWPORT)
        self.page.set_default_timeout(40_000)
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        self.page.route("**/*", self._route)
        self.page.goto(path.resolve().as_uri())
        self.page.wait_for_function("window.dsmc && window.dsmc.ready")
        # The overlay and meshcat's control bar are not the scene: hide them for pixels.
        self.page.evaluate("""() => {
            document.getElementById('dsmc-hud').style.visibility = 'hidden';
            viewer.gui.domElement.style.visibility = 'hidden'; }""")

    def _route(self, route):
        url = route.request.url
        if url.startswith(("file:", "data:", "blob:")):
            route.continue_()
        else:
            self.blocked.append(url)
            route.abort()

    def seek(self, t: float) -> np.ndarray:
        assert self.page.evaluate(f"dsmc.seek({t})") == pytest.approx(t)
        return self.shot()

    def shot(self) -> np.ndarray:
        # Two animation frames: meshcat renders on the frame after a change.
        self.page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        return _decode_png(self.page.screenshot())

    def background(self) -> np.ndarray:
        """The same view with every replay hidden (grid, axes and page gradient remain)."""
        self.page.evaluate("() => { viewer.scene_tree.find(['meshcat']).object.visible = false; viewer.set_dirty(); }")
        img = self.shot()
        self.page.evaluate("() => { viewer.scene_tree.find(['meshcat']).object.visible = true; viewer.set_dirty(); }")
        return img

    def close(self):
        self.page.close()


def _decode_png(data: bytes) -> np.ndarray:
    """RGB in [0, 1], (H, W, 3)."""
    try:
        from PIL import Image

        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=float) / 255.0
    except ImportError:
        import matplotlib.image as mpimg

        return np.asarray(mpimg.imread(io.BytesIO(data), format="png"))[..., :3].astype(float)


def _differs(a: np.ndarray, b: np.ndarray, tol: float = 0.08) -> np.ndarray:
    return np.abs(a - b).max(axis=2) > tol


def _red(img: np.ndarray) -> int:
    """Pixels of the fault colour (0.9, 0.05, 0.05) under any lighting; not the orange trace (r/g ≈ 3)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.count_nonzero((r > 0.3) & (r > 5 * np.maximum(g, b))))


@pytest.fixture()
def paper_page(browser, tmp_path, paper_arm):
    from helpers import synthetic_result

    from dsmc_pin.viz import export_html

    r = synthetic_result(paper_arm, duration=3.0, dt=0.001, faults=((1, 1.0, None),))
    page = Page(browser, export_html(r, tmp_path / "paper.html", fps=30))
    yield page
    page.close()


def test_page_runs_offline_without_errors(paper_page):
    assert paper_page.page.evaluate("typeof MeshCat") == "object"
    assert paper_page.page.evaluate("dsmc.info.runs.length") == 1
    paper_page.seek(2.0)
    assert paper_page.errors == []
    assert paper_page.blocked == [], "the page must not fetch anything"


def test_canvas_shows_the_arm_moving_and_the_fault(paper_page):
    page = paper_page
    before = page.seek(0.5)                      # fault on joint 2 starts at 1.0 s
    assert page.page.evaluate("dsmc.activeFaults()") == []
    after = page.seek(2.5)
    assert page.page.evaluate("dsmc.activeFaults()") == ["k1 = 0.5 from 1 s"]
    bg = page.background()

    h, w = bg.shape[:2]
    arm_px = np.count_nonzero(_differs(before, bg))
    assert arm_px > 0.002 * h * w, f"only {arm_px} pixels show the scene"
    moved = np.count_nonzero(_differs(before, after))
    assert moved > 0.001 * h * w, f"t = 0.5 s and t = 2.5 s differ in only {moved} pixels"
    red_before, red_after = _red(before), _red(after)
    assert red_after > 150, f"the faulted link should be red at 2.5 s ({red_after} red pixels)"
    assert red_before < red_after / 10, (red_before, red_after)

    # The overlay clock follows the animation clock.
    page.page.evaluate("document.getElementById('dsmc-hud').style.visibility = 'visible'")
    page.shot()
    assert page.page.inner_text("#dsmc-time").startswith("t = 2.500 s")
    assert page.errors == []


def test_play_advances_the_clock(paper_page):
    page = paper_page.page
    page.evaluate("dsmc.seek(0.2); dsmc.play()")
    page.wait_for_timeout(700)
    t = page.evaluate("dsmc.time()")
    page.evaluate("dsmc.pause()")
    assert 0.3 < t < 3.0
    assert paper_page.errors == []


def test_ur5_meshes_render(browser, tmp_path, ur5_arm):
    from helpers import UR5_POSE, synthetic_result

    from dsmc_pin.viz import export_html

    r = synthetic_result(ur5_arm, duration=2.0, dt=0.01, faults=((2, 1.0, None),), pose=UR5_POSE)
    page = Page(browser, export_html(r, tmp_path / "ur5.html", fps=30))
    try:
        img = page.seek(1.5)
        bg = page.background()
        h, w = bg.shape[:2]
        assert np.count_nonzero(_differs(img, bg)) > 0.005 * h * w
        assert _red(img) > 100, "the forearm (joint 3 faulted) should be red"
        assert page.errors == [] and page.blocked == []
    finally:
        page.close()
