"""The offline replay opens in a real browser, without a server, and shows the robot moving.

``scara-drake simulate --meshcat`` writes replay.html (Meshcat's StaticHtml: the scene and
the recorded animation, three.js inlined). Headless Chromium (Debian packages ``chromium``
and ``chromium-driver``; WebGL through its software SwiftShader renderer) loads it from a
``file://`` URL with networking disabled and takes two screenshots: the first frame and the
last one (the page's player paused and seeked to the start or the end of the recording,
:func:`prepared`).

Where Chromium is missing the tests skip, saying which package to install, unless the
environment variable CI is set: then they fail, so CI cannot pass without running them
(``.ci/run`` installs the packages and sets CI).

Measured with Chromium 156 on the 1024x768 screenshots of a 2 s setpoint3 run (the camera
``simulate`` sets, scara_drake/sim/replay.py; identical in repeated runs): in the last frame the
arm's materials cover 3065 (arm_orange), 14362 (arm_blue) and 881 (tool_green) pixels (the
robot seen through its ghost, which has converged onto it), in one region 322 x 470 px (0.61
of the height; at 1400 x 900, 0.61 too, against 0.26 with the fixed camera simulate set
before and 0.11 with Meshcat's default camera), arm 2 to the tool 0.33-0.49 of that height
(the quill between); the tool's blob moves 98.7 px from the first frame to the last, and
0.0 px in a replay whose robot stands still; the trail covers 0 pixels in the first frame
and 88 in the last. The thresholds below are well under these numbers (and, for the still
robot, well over).
"""

import colorsys
import os
import shutil
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from scara_drake.app.cli import main
from scara_drake.robot.parameters import default_urdf_path

pytestmark = pytest.mark.browser

CHROMIUM_NAMES = ("chromium", "chromium-browser")
MISSING = ("Chromium is not installed: the browser replay test needs the Debian packages chromium and "
           "chromium-driver (apt-get install -y chromium chromium-driver; .ci/run installs them)")
WIDTH, HEIGHT = 1024, 768
MATERIALS = ("arm_orange", "arm_blue", "tool_green")
HUE_WINDOW = 12.0  # deg either side of the material's hue (measured medians 2-5 deg off)
MIN_PIXELS = {"arm_orange": 1500, "arm_blue": 5000, "tool_green": 300}  # measured 3065, 14362, 881 (last frame)
#: the tool's blob moves more than this from the first frame to the last (measured 98.7 px)
MIN_MOVE_PX = 40.0
#: the trail's pixels in the last frame (measured 88; 0 in the first: it is drawn as travelled)
MIN_TRAIL_PIXELS = 40


def chromium_or_skip() -> str:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("CI"):
        pytest.fail(f"{MISSING}. CI is set, so this fails instead of skipping.")
    pytest.skip(MISSING)


def material_hues() -> dict:
    """Hue [deg] of each robot material, from the URDF (the single source)."""
    root = ET.parse(default_urdf_path()).getroot()
    hues = {}
    for material in root.iter("material"):
        color = material.find("color")
        if material.get("name") in MATERIALS and color is not None:
            r, g, b, _ = (float(v) for v in color.get("rgba").split())
            hues[material.get("name")] = 360.0 * colorsys.rgb_to_hsv(r, g, b)[0]
    assert set(hues) == set(MATERIALS)
    return hues


def screenshot(chromium, html, png, profile, virtual_ms, timeout=180) -> np.ndarray:
    """RGB [0, 1] screenshot of ``html`` after ``virtual_ms`` of virtual time.

    ``--enable-unsafe-swiftshader``: with ``--disable-gpu``, WebGL needs the software
    renderer, which Chromium no longer falls back to silently. A browser that hangs (once
    seen under heavy load, not reproduced) is killed after ``timeout`` s and started once
    more with a fresh profile; a second hang fails the test.
    """
    from matplotlib.image import imread

    for attempt in (1, 2):
        cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
               "--disable-background-networking", "--no-first-run", "--disable-component-update",
               "--disable-sync", "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio",
               f"--user-data-dir={profile}-{attempt}", f"--screenshot={png}", f"--window-size={WIDTH},{HEIGHT}",
               f"--virtual-time-budget={virtual_ms}", html.resolve().as_uri()]
        try:
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
            break
        except subprocess.TimeoutExpired:
            if attempt == 2:
                pytest.fail(f"chromium did not finish a screenshot of {html.name} within {timeout} s, twice")
    assert run.returncode == 0 and png.is_file(), f"chromium failed ({run.returncode}): {run.stderr[-2000:]}"
    return imread(png)[..., :3]


def masks(image) -> dict:
    """Pixels of each material: saturated, not dark, hue near the material's."""
    import matplotlib.colors as mc

    hsv = mc.rgb_to_hsv(image)
    hue, sat, val = hsv[..., 0] * 360.0, hsv[..., 1], hsv[..., 2]
    out = {}
    for name, h0 in material_hues().items():
        dh = np.abs((hue - h0 + 180.0) % 360.0 - 180.0)
        out[name] = (dh <= HUE_WINDOW) & (sat > 0.5) & (val > 0.3)
    return out


def bbox(mask):
    ys, xs = np.nonzero(mask)
    return xs.min(), xs.max(), ys.min(), ys.max()


def gap(a, b) -> float:
    """Pixels between two bounding boxes (0 if they touch or overlap)."""
    dx = max(a[0] - b[1], b[0] - a[1], 0)
    dy = max(a[2] - b[3], b[2] - a[3], 0)
    return float(np.hypot(dx, dy))


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    chromium = chromium_or_skip()
    out = tmp_path_factory.mktemp("replay")
    assert main(["simulate", "--reference", "setpoint3", "--duration", "2", "--out", str(out), "--meshcat"]) == 0
    html = out / "replay.html"
    text = html.read_text()
    assert "<script" in text and 'src="http' not in text  # self-contained: no script fetched
    return first_and_last(chromium, html, out)


@pytest.fixture(scope="module")
def still_shots(tmp_path_factory):
    """The first and last frames of a replay whose robot does not move: setpoint1 started on
    its own setpoint, without noise."""
    from scara_drake.app.meshcat_utils import start_meshcat
    from scara_drake.sim.simulate import simulate

    chromium = chromium_or_skip()
    out = tmp_path_factory.mktemp("still")
    simulate("setpoint1", initial_q=[0.5, 0.8, 0.1, 0.6], duration_s=2.0, noise_std=0.0, meshcat=start_meshcat(),
             out=out, figures=False)
    return first_and_last(chromium, out / "replay.html", out)


#: injected after the viewer is created. Headless Chromium takes a screenshot on a new
#: compositor frame; a Meshcat page whose animation has ended (or is paused) stops drawing,
#: and the screenshot then waits forever: seen on CI (the 2 s animation played under
#: --virtual-time-budget=3000 hung twice, 60 s each) and here with a paused page. So the
#: page is redrawn on every animation frame.
REDRAW = """
    const redraw = () => { viewer.set_dirty(); requestAnimationFrame(redraw); };
    redraw();
"""
#: ...and once the recording is loaded by the page's own commands, pause Meshcat's player and
#: seek it to SEEK_TIME (0: the first frame; animator.duration: the last). Both pictures are
#: taken this way: left playing, the first picture showed whatever frame the player had
#: reached when Chromium took it (with Chromium 156, nearly the last one: "moved 4.1 px").
SEEK = """
    const play_commands = viewer.handle_command_bytearray.bind(viewer);
    viewer.handle_command_bytearray = (bytes) => {
      play_commands(bytes);
      const animator = viewer.animator;
      if (animator.actions && animator.actions.length) { animator.pause(); animator.seek(SEEK_TIME); }
    };
"""


def prepared(html, name, seek_to_the_end):
    """A copy of replay.html that keeps drawing and shows the recording's first frame, or with
    ``seek_to_the_end`` its last, at once (through the page's own player, ``viewer.animator``:
    what is tested is still the recorded animation)."""
    text = html.read_text()
    anchor = 'var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));'
    assert text.count(anchor) == 1, "Meshcat's StaticHtml changed: the viewer is created differently"
    out = html.with_name(f"replay_{name}.html")
    seek = SEEK.replace("SEEK_TIME", "animator.duration" if seek_to_the_end else "0")
    out.write_text(text.replace(anchor, anchor + REDRAW + seek))
    return out


def first_and_last(chromium, html, out):
    """Screenshots of the first and the last frame of ``html``'s recording."""
    first = screenshot(chromium, prepared(html, "first", seek_to_the_end=False), out / "first.png", out / "profile1", 1)
    last = screenshot(chromium, prepared(html, "last", seek_to_the_end=True), out / "last.png", out / "profile2", 1)
    return first, last


def tool_moved_px(first, last) -> float:
    """How far the tool's blob moved between two screenshots [px]."""
    centre = lambda m: np.array(np.nonzero(m)).mean(axis=1)  # noqa: E731
    return float(np.linalg.norm(centre(masks(last)["tool_green"]) - centre(masks(first)["tool_green"])))


def test_replay_screenshot_shows_the_robot(shots):
    _, image = shots
    assert image.shape == (HEIGHT, WIDTH, 3)
    assert image.std() > 0.05  # not blank: measured 0.14 (a flat page is 0)
    found = masks(image)
    counts = {name: int(m.sum()) for name, m in found.items()}
    for name, minimum in MIN_PIXELS.items():
        assert counts[name] >= minimum, counts
    boxes = {name: bbox(m) for name, m in found.items()}
    x0 = min(b[0] for b in boxes.values())
    x1 = max(b[1] for b in boxes.values())
    y0 = min(b[2] for b in boxes.values())
    y1 = max(b[3] for b in boxes.values())
    # one robot: the arms touch, the tool hangs below arm 2's end on the quill
    assert gap(boxes["arm_orange"], boxes["arm_blue"]) <= 5, boxes
    assert boxes["tool_green"][2] > boxes["arm_blue"][2], boxes
    assert gap(boxes["arm_blue"], boxes["tool_green"]) <= 0.6 * (y1 - y0), boxes  # measured 0.33-0.49
    # ...framed by the camera simulate sets: large, whole and in the middle of the view, and
    # nothing else in the picture has its colours (they all lie in one region)
    assert y1 - y0 >= 0.4 * HEIGHT, (x0, x1, y0, y1)  # measured 0.61 (Meshcat's default camera: 0.12)
    assert 0 < x0 and x1 < WIDTH - 1 and 0 < y0 and y1 < HEIGHT - 1, (x0, x1, y0, y1)
    assert WIDTH / 4 < (x0 + x1) / 2 < 3 * WIDTH / 4 and HEIGHT / 4 < (y0 + y1) / 2 < 3 * HEIGHT / 4


def trail_pixels(image) -> int:
    """Pixels of the tool's trail colour (scara_drake.sim.replay.TRAIL_RGBA)."""
    import matplotlib.colors as mc

    from scara_drake.sim.replay import TRAIL_RGBA

    h0 = 360.0 * colorsys.rgb_to_hsv(TRAIL_RGBA.r(), TRAIL_RGBA.g(), TRAIL_RGBA.b())[0]
    hsv = mc.rgb_to_hsv(image)
    dh = np.abs((hsv[..., 0] * 360.0 - h0 + 180.0) % 360.0 - 180.0)
    return int(((dh <= HUE_WINDOW) & (hsv[..., 1] > 0.5) & (hsv[..., 2] > 0.3)).sum())


def test_replay_draws_the_tool_trail_as_it_is_travelled(shots):
    first, last = shots
    assert trail_pixels(first) <= 5, trail_pixels(first)  # measured 0: hidden at the start
    assert trail_pixels(last) >= MIN_TRAIL_PIXELS, trail_pixels(last)


def test_replay_shows_the_robot_moving(shots):
    first, last = shots
    for image in (first, last):
        assert masks(image)["tool_green"].sum() >= MIN_PIXELS["tool_green"]
    moved = tool_moved_px(first, last)
    assert moved > MIN_MOVE_PX, f"the tool moved {moved:.1f} px between the first and the last frame"


def test_the_moving_check_fails_on_a_robot_that_stands_still(still_shots):
    """The same pictures of a replay whose robot does not move: the check above would fail."""
    first, last = still_shots
    moved = tool_moved_px(first, last)
    assert moved < MIN_MOVE_PX / 4, f"a robot at rest moved {moved:.1f} px"


def test_missing_chromium_skips_with_the_package_name_but_fails_under_ci(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="Debian packages chromium and chromium-driver"):
        chromium_or_skip()
    monkeypatch.setenv("CI", "1")
    with pytest.raises(pytest.fail.Exception, match="CI is set, so this fails instead of skipping"):
        chromium_or_skip()
