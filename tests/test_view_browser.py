"""`cablegrad view` in a real browser: headless Chromium (Debian's ``chromium``) driven by
Playwright, checked from the rendered page's pixels, not from the server's state.

- the 3-D canvas is drawn (the robot's orange is on it, the page is not blank);
- the time slider, moved with the keyboard as a user would, moves the robot on the canvas;
- a cable's slider re-simulates (the scene's dynamic simulator here) and the pose on the canvas
  changes;
- the page asks nothing of the network but the viewer's own address (viser serves its client
  from its package), checked by refusing every other request.

Without Playwright or Chromium the test skips, unless ``CABLEGRAD_REQUIRE_BROWSER=1`` (set by
.ci/run), which makes their absence a failure. ``CABLEGRAD_VIEW_SCREENSHOTS=DIR`` keeps the
screenshots there (docs/images/ holds the ones the docs show).
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

import cablegrad as cg

pytest.importorskip("viser")

pytestmark = pytest.mark.slow

REQUIRE = os.environ.get("CABLEGRAD_REQUIRE_BROWSER") == "1"
EXAMPLE = Path(cg.__file__).parent / "data" / "scenes" / "example.toml"
# Headless Chromium has no GPU here: WebGL through SwiftShader (software).
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox",
                 "--ignore-gpu-blocklist"]
VIEWPORT = {"width": 1000, "height": 640}


def _chromium() -> str:
    problems = []
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        problems.append("Playwright is not installed (pip install playwright)")
    exe = os.environ.get("CABLEGRAD_CHROMIUM") or shutil.which("chromium") \
        or shutil.which("chromium-browser")
    if not exe:
        problems.append("no chromium on PATH (apt-get install chromium)")
    if problems:
        message = "the browser test needs a browser: " + "; ".join(problems)
        if REQUIRE:
            pytest.fail(message + " (CABLEGRAD_REQUIRE_BROWSER=1)")
        pytest.skip(message)
    return exe


@pytest.fixture(scope="module")
def browser():
    exe = _chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("view")
    path = folder / "tiny.toml"
    path.write_text(EXAMPLE.read_text().replace("duration = 0.25", "duration = 0.04"))
    return path


@pytest.fixture(scope="module")
def run_folder(tiny) -> Path:
    """A real two-start run of the tiny scene; a rate of 1000 takes the pull ratio to about 1
    in one step, so the result's pose is far from the rest pose."""
    out = tiny.parent / "run"
    pipe = cg.Pipeline(cg.load_scene(tiny))
    cg.optimize(pipe, iterations=2, lr=1000.0, upper=1.5, starts=2, out=out, progress=False)
    return out


def keep(image: Path, name: str) -> None:
    """Copy a screenshot to ``$CABLEGRAD_VIEW_SCREENSHOTS`` (when set), as a 256-colour PNG so
    the copies kept in docs/images/ stay small."""
    target = os.environ.get("CABLEGRAD_VIEW_SCREENSHOTS")
    if target:
        from PIL import Image

        Path(target).mkdir(parents=True, exist_ok=True)
        with Image.open(image) as im:
            im.convert("RGB").quantize(256).save(Path(target) / name, optimize=True)


def open_page(browser, url: str):
    page = browser.new_page(viewport=VIEWPORT)
    external: list[str] = []

    def route(r):
        if r.request.url.startswith(url.replace("http://", "ws://")) or \
                r.request.url.startswith(url) or r.request.url.startswith(("data:", "blob:")):
            r.continue_()
        else:
            external.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.goto(url)
    page.get_by_text("Connected").wait_for(timeout=60_000)
    page.wait_for_selector("[role=slider]", timeout=60_000)
    # The client says software WebGL is slow; its notice would cover part of the canvas.
    close = page.locator(".mantine-Notification-root button")
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not close.count():
        time.sleep(0.1)
    if close.count():
        close.first.click()
    return page, external


def canvas_rgb(page, path: Path) -> np.ndarray:
    """The 3-D view's pixels: a screenshot of the largest canvas on the page."""
    import imageio.v3 as iio

    canvases = page.locator("canvas")
    boxes = [canvases.nth(i).bounding_box() or {"width": 0, "height": 0}
             for i in range(canvases.count())]
    big = int(np.argmax([b["width"] * b["height"] for b in boxes]))
    canvases.nth(big).screenshot(path=str(path))
    return np.asarray(iio.imread(path))[..., :3].astype(np.int32)


def robot_pixels(rgb: np.ndarray) -> np.ndarray:
    """Where the robot's orange is (shaded, partly see-through): red over green over blue."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return (r > 90) & (r > g * 1.25) & (g > b * 1.3)


def slider(page, label: str):
    """The thumb of the panel's slider labelled `label`."""
    lab = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$")).first
    target = lab.get_attribute("for")
    return page.locator(f"[id='{target}'] [role=slider]")


def changed_view(page, before_mask: np.ndarray, path: Path, least: int = 300,
                 timeout: float = 30.0) -> tuple[np.ndarray, int]:
    """Screenshots until the robot's pixels differ from `before_mask` in at least `least`
    places (the client redraws a little after the message arrives)."""
    end = time.monotonic() + timeout
    while True:
        rgb = canvas_rgb(page, path)
        moved = int(np.sum(robot_pixels(rgb) ^ before_mask))
        if moved >= least or time.monotonic() > end:
            return rgb, moved
        time.sleep(0.3)


def wait_until_text(page, pattern: str, timeout: float = 60.0) -> None:
    page.get_by_text(re.compile(pattern)).first.wait_for(timeout=timeout * 1000)


def wait_played(page, thumb, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if thumb.get_attribute("aria-valuenow") == thumb.get_attribute("aria-valuemax") and \
                page.get_by_role("button", name="Play").count():
            return
        time.sleep(0.1)
    raise AssertionError("the trajectory did not play to its end")


def test_run_page_draws_the_robot_and_the_time_slider_moves_it(browser, run_folder, tmp_path):
    from cablegrad.view.server import open_viewer

    served = open_viewer(run_folder, port=0)
    try:
        page, external = open_page(browser, served.url)
        wait_until_text(page, r"frame \d+ of \d+")
        frame = slider(page, "frame")
        assert frame.get_attribute("aria-valuenow") == frame.get_attribute("aria-valuemax")
        end = canvas_rgb(page, tmp_path / "end.png")
        # Not blank: the robot's orange, the grid and the background are on the canvas.
        mask_end = robot_pixels(end)
        assert mask_end.sum() > 2000, mask_end.sum()
        assert len(np.unique(end.reshape(-1, 3), axis=0)) > 50
        page.screenshot(path=str(tmp_path / "run_page.png"))
        keep(tmp_path / "run_page.png", "view_run.png")
        assert page.get_by_text(re.compile("2 starts; the result is start")).count() == 1
        frame.focus()
        page.keyboard.press("Home")                        # the time slider to t = 0
        wait_until_text(page, r"t = 0\.0000 s \(frame 0 of")
        assert frame.get_attribute("aria-valuenow") == "0"
        rest, moved = changed_view(page, mask_end, tmp_path / "rest.png")
        assert moved >= 300, f"the robot moved by {moved} pixels on the canvas"
        assert robot_pixels(rest).sum() > 2000
        assert external == [], external
        page.close()
    finally:
        served.stop()


def test_scene_page_cable_slider_changes_the_pose(browser, tiny, tmp_path):
    from cablegrad.view.server import open_viewer

    # The scene's own dynamic simulator, named (the default is the built-in "static"): the
    # slider then re-simulates and plays a rollout, the longer path through the page.
    served = open_viewer(tiny, port=0, simulator="warp")
    assert not served.controls.static
    try:
        page, external = open_page(browser, served.url)
        wait_until_text(page, r"p = \[0\.0\]: loss")
        frame = slider(page, "frame")
        wait_played(page, frame)
        mask_rest = robot_pixels(canvas_rgb(page, tmp_path / "p0.png"))
        assert mask_rest.sum() > 2000
        cable = slider(page, "cable0")
        cable.focus()
        page.keyboard.press("End")                         # the pull ratio to its maximum
        wait_until_text(page, r"p = \[2\.0\]: loss")
        wait_played(page, frame)
        pulled, moved = changed_view(page, mask_rest, tmp_path / "p2.png")
        assert moved >= 300, f"the robot moved by {moved} pixels on the canvas"
        assert cable.get_attribute("aria-valuenow") == "2"
        page.get_by_text("Depth images").click()            # show the rig's depth images
        time.sleep(1.0)
        page.screenshot(path=str(tmp_path / "scene_page.png"))
        keep(tmp_path / "scene_page.png", "view_scene.png")
        assert external == [], external
        page.close()
    finally:
        served.stop()
