"""The offline replay opens in a real browser, without a server, and shows the robot moving.

``scara-drake simulate --meshcat`` writes replay.html (Meshcat's StaticHtml: the scene and
the recorded animation, three.js inlined). Headless Chromium (Debian packages ``chromium``
and ``chromium-driver``; WebGL through its software SwiftShader renderer) loads it from a
``file://`` URL with networking disabled and takes two screenshots: the first frame, and the
last one (the page's player seeked to the end of the recording, :func:`prepared`).

Where Chromium is missing the tests skip, saying which package to install, unless the
environment variable CI is set: then they fail, so CI cannot pass without running them
(``.ci/run`` installs the packages and sets CI).

Measured on the 1024x768 screenshots of a 2 s setpoint3 run (the camera ``simulate`` sets,
the robot ~250 x 190 px in the middle; identical in repeated runs): the arm's materials cover
3300-4300 (arm_orange), 5000-6000 (arm_blue) and 347-570 (tool_green) pixels, in touching
blobs (arm 2 to the tool: 67-91 px, the quill between); the tool's blob moves 46 px from the
first frame (virtual time 1 ms) to the last (the robot converging onto the reference; the
same with the player seeked to the end). With
Meshcat's default camera (before ``simulate`` set one) the counts were ~870, ~700 and 100-120
and the move 15.8 px. The thresholds below are well under these numbers.
"""

import colorsys
import os
import shutil
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from scara_drake.cli import main
from scara_drake.parameters import default_urdf_path

pytestmark = pytest.mark.browser

CHROMIUM_NAMES = ("chromium", "chromium-browser")
MISSING = ("Chromium is not installed: the browser replay test needs the Debian packages chromium and "
           "chromium-driver (apt-get install -y chromium chromium-driver; .ci/run installs them)")
WIDTH, HEIGHT = 1024, 768
MATERIALS = ("arm_orange", "arm_blue", "tool_green")
HUE_WINDOW = 12.0  # deg either side of the material's hue (measured medians 2-5 deg off)
MIN_PIXELS = {"arm_orange": 1500, "arm_blue": 1500, "tool_green": 150}  # measured 3300+, 5000+, 345+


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


def screenshot(chromium, html, png, profile, virtual_ms, timeout=60) -> np.ndarray:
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
    first = screenshot(chromium, prepared(html, "first", seek_to_the_end=False), out / "first.png", out / "profile1", 1)
    last = screenshot(chromium, prepared(html, "last", seek_to_the_end=True), out / "last.png", out / "profile2", 1)
    return first, last


#: injected after the viewer is created. Headless Chromium takes a screenshot on a new
#: compositor frame; a Meshcat page whose animation has ended (or is paused) stops drawing,
#: and the screenshot then waits forever: seen on CI (the 2 s animation played under
#: --virtual-time-budget=3000 hung twice, 60 s each) and here with a paused page. So the
#: page is redrawn on every animation frame.
REDRAW = """
    const redraw = () => { viewer.set_dirty(); requestAnimationFrame(redraw); };
    redraw();
"""
#: ...and for the last frame: once the recording is loaded by the page's own commands,
#: pause Meshcat's player and seek it to the recording's end
SEEK_TO_THE_END = """
    const play_commands = viewer.handle_command_bytearray.bind(viewer);
    viewer.handle_command_bytearray = (bytes) => {
      play_commands(bytes);
      const animator = viewer.animator;
      if (animator.actions && animator.actions.length) { animator.pause(); animator.seek(animator.duration); }
    };
"""


def prepared(html, name, seek_to_the_end):
    """A copy of replay.html that keeps drawing and, with ``seek_to_the_end``, shows the
    recording's last frame at once (through the page's own player, ``viewer.animator``: what
    is tested is still the recorded animation)."""
    text = html.read_text()
    anchor = 'var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));'
    assert text.count(anchor) == 1, "Meshcat's StaticHtml changed: the viewer is created differently"
    out = html.with_name(f"replay_{name}.html")
    out.write_text(text.replace(anchor, anchor + REDRAW + (SEEK_TO_THE_END if seek_to_the_end else "")))
    return out


def test_replay_screenshot_shows_the_robot(shots):
    _, image = shots
    assert image.shape == (HEIGHT, WIDTH, 3)
    assert image.std() > 0.05  # not blank: measured 0.14 (a flat page is 0)
    found = masks(image)
    counts = {name: int(m.sum()) for name, m in found.items()}
    for name, minimum in MIN_PIXELS.items():
        assert counts[name] >= minimum, counts
    boxes = {name: bbox(m) for name, m in found.items()}
    # one robot: the arms touch, the tool hangs from arm 2's end on the quill (~90 px)
    assert gap(boxes["arm_orange"], boxes["arm_blue"]) <= 5, boxes
    assert gap(boxes["arm_blue"], boxes["tool_green"]) <= 130, boxes  # measured 67-91
    # ...and nothing else in the picture has its colours: they all lie in one compact region
    x0 = min(b[0] for b in boxes.values())
    x1 = max(b[1] for b in boxes.values())
    y0 = min(b[2] for b in boxes.values())
    y1 = max(b[3] for b in boxes.values())
    assert x1 - x0 < WIDTH / 3 and y1 - y0 < HEIGHT / 3, (x0, x1, y0, y1)
    assert WIDTH / 4 < (x0 + x1) / 2 < 3 * WIDTH / 4 and HEIGHT / 4 < (y0 + y1) / 2 < 3 * HEIGHT / 4


def test_replay_shows_the_robot_moving(shots):
    first, last = shots
    before, after = masks(first), masks(last)
    assert before["tool_green"].sum() >= MIN_PIXELS["tool_green"]
    centre = lambda m: np.array(np.nonzero(m)).mean(axis=1)  # noqa: E731
    moved = np.linalg.norm(centre(after["tool_green"]) - centre(before["tool_green"]))
    assert moved > 20.0, f"the tool moved {moved:.1f} px between the first and the last frame"  # measured 46


def test_missing_chromium_skips_with_the_package_name_but_fails_under_ci(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="Debian packages chromium and chromium-driver"):
        chromium_or_skip()
    monkeypatch.setenv("CI", "1")
    with pytest.raises(pytest.fail.Exception, match="CI is set, so this fails instead of skipping"):
        chromium_or_skip()
