"""A real browser opens the CLI's replay.html: the arm moves, the sphere lights up.

Headless Chromium (Debian's ``chromium`` package, installed by ``.ci/run``)
driven by Playwright, with the system browser as executable (never
``playwright install``), a fresh profile, and every network request refused:
the replay must render from the file alone. Screenshots are saved as test
artefacts in ``$PTSF_TEST_ARTIFACTS`` (default ``out/test-artifacts``).

Skipped when no Chromium is installed, except on CI (``CI`` set), where the
missing browser is a failure.
"""

import io
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # a headless browser on full runs (20-50 s each)

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEWPORT = {"width": 960, "height": 640}
ROOT = Path(__file__).resolve().parent.parent


def _chromium() -> str:
    path = os.environ.get("PTSF_CHROMIUM") or shutil.which("chromium") or ""
    if not path or not os.access(path, os.X_OK):
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs it)")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return path


def _artifacts() -> Path:
    path = Path(os.environ.get("PTSF_TEST_ARTIFACTS", ROOT / "out" / "test-artifacts"))
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """The paper's PTSf run through the CLI, as a user makes it."""
    out = tmp_path_factory.mktemp("browser") / "ptsf"
    result = subprocess.run(
        [sys.executable, "-m", "ptsf_drake.run", "--filter", "ptsf", "--quiet",
         "--output-dir", str(out)],
        cwd=out.parent, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return out, np.load(out / "log.npz")


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """One headless Chromium (a fresh profile) for the module's pages."""
    sync_api = pytest.importorskip("playwright.sync_api")
    executable = _chromium()
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_api.sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(profile),
            executable_path=executable,
            args=CHROMIUM_FLAGS,
            headless=True,
            viewport=VIEWPORT,
        )
        try:
            yield context
        finally:
            context.close()


def _open(browser, url: str, *, allow=("file:", "data:", "blob:")):
    """A new page at ``url``, every request refused but those to ``allow``;
    returns (page, problems, refused requests)."""
    problems, requests = [], []

    def route(r):
        if r.request.url.startswith(allow):
            return r.continue_()
        requests.append(r.request.url)
        return r.abort()

    pg = browser.new_page()
    pg.route("**/*", route)
    pg.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    pg.on(
        "console",
        lambda m: (
            problems.append(f"console error: {m.text}") if m.type == "error" else None
        ),
    )
    pg.goto(url)
    return pg, problems, requests


def _wait_for_replay(pg):
    pg.wait_for_function(
        "typeof viewer !== 'undefined' && viewer.animator.actions.length > 0",
        timeout=60_000,
    )
    pg.evaluate("viewer.animator.pause()")


@pytest.fixture(scope="module")
def page(cli_run, browser):
    out, _ = cli_run
    pg, problems, requests = _open(browser, (out / "replay.html").as_uri())
    _wait_for_replay(pg)
    yield pg, problems, requests
    pg.close()


def _show(pg, t: float):
    pg.evaluate(f"viewer.animator.seek({t})")
    pg.evaluate(
        "new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))"
    )
    png = pg.screenshot()
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int), png


def _sphere_on_screen(pg, radius_m: float):
    """Centre and radius, in pixels, of /ptsf/sphere0 as the camera sees it."""
    return pg.evaluate(
        """(R) => {
        const o = viewer.scene_tree.find(['ptsf', 'sphere0']).object;
        const c = o.getWorldPosition(o.position.clone());
        const right = c.clone().setFromMatrixColumn(viewer.camera.matrixWorld, 0);
        const edge = c.clone().addScaledVector(right, R);
        const rect = viewer.renderer.domElement.getBoundingClientRect();
        const px = (p) => {
          const q = p.clone().project(viewer.camera);
          return [(q.x + 1) / 2 * rect.width + rect.left,
                  (1 - q.y) / 2 * rect.height + rect.top];
        };
        const a = px(c), b = px(edge);
        return [a[0], a[1], Math.hypot(b[0] - a[0], b[1] - a[1])];
      }""",
        radius_m,
    )


def _colours_in_disc(img, cx, cy, r):
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    inside = (xx - cx) ** 2 + (yy - cy) ** 2 <= (0.6 * r) ** 2
    px = img[inside]
    red, green, blue = px[:, 0], px[:, 1], px[:, 2]
    # Hues of the translucent sphere over any background (white, the torso).
    orange = (red > 70) & (red > 2 * blue + 40) & (green > 0.35 * red)
    orange &= green < 0.85 * red
    bluish = blue > red + 30
    return orange.mean(), bluish.mean()


def _arm_mask(img):
    """Baxter's red links: strongly red, dark green and blue."""
    red, green, blue = img[..., 0], img[..., 1], img[..., 2]
    return (red > 60) & (red > 2.5 * green) & (red > 2.5 * blue)


def test_replay_loads_without_errors_or_network(page):
    pg, problems, requests = page
    assert problems == []
    assert requests == []  # everything is inside replay.html
    size = pg.evaluate(
        "(() => { const c = document.querySelector('canvas');"
        " return [c.width, c.height]; })()"
    )
    assert size[0] >= 0.9 * VIEWPORT["width"] and size[1] >= 0.9 * VIEWPORT["height"]


def test_replay_renders_a_scene(page):
    pg, _, _ = page
    img, png = _show(pg, 0.0)
    (_artifacts() / "replay_t0.png").write_bytes(png)
    colours = np.unique(img.reshape(-1, 3) // 8, axis=0)
    assert len(colours) > 50  # shaded geometry, not a blank or flat page
    background = np.all(img > 245, axis=-1)
    assert 0.1 < 1 - background.mean() < 0.95
    assert _arm_mask(img).sum() > 1000  # the arm is on screen


def test_replay_shows_the_arm_moving(page):
    pg, _, _ = page
    start, _ = _show(pg, 0.0)
    end, png = _show(pg, 6.0)
    (_artifacts() / "replay_tT.png").write_bytes(png)
    a, b = _arm_mask(start), _arm_mask(end)
    assert a.sum() > 1000 and b.sum() > 1000
    assert (a ^ b).sum() > 0.3 * a.sum()  # the links are elsewhere at T


def test_replay_colours_the_sphere_while_the_filter_guards_it(page, cli_run):
    pg, _, _ = page
    _, log = cli_run
    t, active = log["t"], log["active"][:, 0].astype(bool)
    on = t[active]
    assert on.size > 0  # the PTSf acts on the sphere in the paper's run
    t_on = float(np.median(on))
    t_off = 0.5 * float(on.min())
    assert not active[t <= t_off + 0.05].any()
    cx, cy, r = _sphere_on_screen(pg, 0.15)
    assert r > 20  # large enough on screen to measure
    img_off, _ = _show(pg, t_off)
    img_on, png = _show(pg, t_on)
    (_artifacts() / "replay_sphere_active.png").write_bytes(png)
    orange_off, blue_off = _colours_in_disc(img_off, cx, cy, r)
    orange_on, blue_on = _colours_in_disc(img_on, cx, cy, r)
    print(
        f"sphere disc: idle orange {orange_off:.2f} blue {blue_off:.2f}; "
        f"active orange {orange_on:.2f} blue {blue_on:.2f}"
    )
    assert blue_off > 0.5 and orange_off < 0.02, (orange_off, blue_off)
    assert orange_on > 0.5 and blue_on < 0.02, (orange_on, blue_on)


# ---- the side-by-side comparison ----------------------------------------------


@pytest.fixture(scope="module")
def comparison(browser, tmp_path_factory):
    """The four methods' first 2.6 s side by side, as --compare writes them."""
    from ptsf_drake.baxter.compare import ALL_METHODS
    from ptsf_drake.baxter.scenario import Scenario
    from ptsf_drake.baxter.simulation import simulate
    from ptsf_drake.baxter.visualization import write_comparison_replay

    base = Scenario(sim_duration_s=2.6)
    logs = {m.label: simulate(m.scenario(base)) for m in ALL_METHODS}
    path = write_comparison_replay(
        logs, tmp_path_factory.mktemp("compare") / "replay.html"
    )
    pg, problems, requests = _open(browser, path.as_uri())
    _wait_for_replay(pg)
    yield pg, problems, requests, logs
    pg.close()


def _on_screen(pg, path: list[str]):
    """Pixel coordinates of the origin of the scene node ``path``."""
    return pg.evaluate(
        """(path) => {
        const o = viewer.scene_tree.find(path).object;
        const p = o.getWorldPosition(o.position.clone()).project(viewer.camera);
        const rect = viewer.renderer.domElement.getBoundingClientRect();
        return [(p.x + 1) / 2 * rect.width + rect.left,
                (1 - p.y) / 2 * rect.height + rect.top];
      }""",
        path,
    )


def test_comparison_shows_four_labelled_arms_at_once(comparison):
    pg, problems, requests, logs = comparison
    assert problems == [] and requests == []
    img, png = _show(pg, 2.5)
    (_artifacts() / "compare_side_by_side.png").write_bytes(png)
    arms = _arm_mask(img)
    xs = []
    for i in range(len(logs)):
        # Each run's sign is in the scene, visible, above its own arm.
        visible = pg.evaluate(
            f"viewer.scene_tree.find(['ptsf', 'run{i}', 'label']).object.visible"
        )
        assert visible
        x, y = _on_screen(
            pg, ["drake", "visualizer", f"run{i}", "baxter_right_arm", "right_tool"]
        )
        assert 0 < x < VIEWPORT["width"] and 0 < y < VIEWPORT["height"]
        _, label_y = _on_screen(pg, ["ptsf", f"run{i}", "label"])
        assert label_y < y  # above
        xs.append(x)
        # Red links near the projected tool of arm i.
        x0, x1 = int(max(x - 40, 0)), int(min(x + 40, VIEWPORT["width"]))
        y0, y1 = int(max(y - 120, 0)), int(min(y + 20, VIEWPORT["height"]))
        assert arms[y0:y1, x0:x1].sum() > 50, i
    assert xs == sorted(xs)  # left to right, in the order given
    assert min(np.diff(xs)) > 100  # apart, not overlaid
    # At t = 2.5 s the filters hold the tool out of the sphere; the nominal
    # alone has driven it in (its sphere stays blue: no filter guards it).
    nominal = list(logs.values())[-1]
    k = round(2.5 / 1e-3)
    assert np.linalg.norm(nominal.p_tool[k] - [0.70, -0.42, 0.23]) < 0.15
    for log in list(logs.values())[:3]:
        assert log.h[k, 0] > 0


# ---- the live page of an interactive session ----------------------------------


@pytest.fixture(scope="module")
def live_session(tmp_path_factory):
    """``--interactive`` in a subprocess (1 s runs): its URL and the process."""
    out = tmp_path_factory.mktemp("interactive") / "session"
    scenario = out.parent / "short.yaml"  # then it waits, and leaves the CPU
    scenario.write_text("sim_duration_s: 1.0\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "ptsf_drake.run", "--interactive", "--quiet",
         "--scenario", str(scenario), "--duration-limit", "90",
         "--output-dir", str(out)],
        cwd=out.parent, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    line = proc.stdout.readline()
    match = re.search(r"http://localhost:\d+", line)
    if match is None:
        proc.kill()
        pytest.fail(f"no URL in {line!r}: {proc.communicate()[1]}")
    yield match.group(0), proc, out
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


CONTROLS = [
    "Restart",
    "Filter: PTSf",
    "Filter: ESf rho=4",
    "Filter: ESf rho=1.5",
    "Filter: none",
    "Quit",
    "sphere x (m)",
    "sphere y (m)",
    "sphere z (m)",
    "sphere radius (m)",
    "table height (m)",
]


def test_live_page_shows_the_controls_and_they_drive_the_session(browser, live_session):
    url, proc, out = live_session
    pg, problems, requests = _open(
        browser, url, allow=("http://localhost", "data:", "blob:")
    )
    names = "Array.from(document.querySelectorAll('li.cr .property-name'))"
    pg.wait_for_function(f"{names}.some(e => e.innerText == 'Quit')", timeout=60_000)
    shown = pg.evaluate(f"{names}.map(e => e.innerText)")
    assert [c for c in CONTROLS if c not in shown] == []
    buttons = pg.evaluate(
        "Array.from(document.querySelectorAll('li.cr.function .property-name'))"
        ".map(e => e.innerText)"
    )
    sliders = pg.evaluate(
        "Array.from(document.querySelectorAll('li.cr.number .property-name'))"
        ".map(e => e.innerText)"
    )
    assert set(CONTROLS[:6]) <= set(buttons) and set(CONTROLS[6:]) <= set(sliders)
    # A real click switches the filter; the session then runs the ESf.
    pg.click("text=Open Controls")
    pg.click("li.cr.function:has-text('Filter: ESf rho=1.5')")
    pg.wait_for_timeout(1500)
    (_artifacts() / "live_controls.png").write_bytes(pg.screenshot())
    pg.click("li.cr.function:has-text('Quit')")
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert problems == [] and requests == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["filter"] == "esf" and summary["scenario"]["rho"] == 1.5
    assert "last run: ESf rho=1.5" in stdout
    pg.close()
