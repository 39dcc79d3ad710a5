"""What replay.html shows besides the recorded robot (scara_drake/sim/replay.py): the reference
as a ghost, the tool's trail drawn as it is travelled, and a camera that frames the robot.

The recording is checked through stand-ins for Meshcat and its MeshcatAnimation that keep
what they are given (a MeshcatAnimation cannot be read back from Python); the page itself is
checked in a browser by tests/test_browser_replay.py.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from scara_drake.base.state import POSITION_INDICES, join
from scara_drake.robot.kinematics import ScaraKinematics
from scara_drake.sim import replay


class Animation:
    """Keeps the keyframes given; frame numbers as MeshcatAnimation's (floor of time x fps)."""

    def __init__(self, fps=64.0):
        self.fps, self.transforms, self.properties = fps, {}, {}

    def frames_per_second(self):
        return self.fps

    def start_time(self):
        return 0.0

    def frame(self, time):
        return int(math.floor(time * self.fps))

    def SetTransform(self, frame, path, X):
        self.transforms[(frame, path)] = X

    def SetProperty(self, frame, path, name, value):
        self.properties[(frame, path, name)] = value


class Scene:
    """Keeps the objects, lines, transforms and camera given to a Meshcat."""

    def __init__(self):
        self.objects, self.lines, self.transforms, self.camera = {}, {}, {}, {}

    def SetObject(self, path, shape, rgba):
        self.objects[path] = (shape, rgba)

    def SetTransform(self, path, X):
        self.transforms[path] = X

    def SetLine(self, path, vertices, width, rgba):
        self.lines[path] = (np.asarray(vertices).T.copy(), rgba)

    def SetCamera(self, camera):
        self.camera["lens"] = camera

    def SetCameraPose(self, camera_in_world, target_in_world):
        self.camera["pose"] = (np.asarray(camera_in_world), np.asarray(target_in_world))

    PerspectiveCamera = staticmethod(lambda **kw: SimpleNamespace(**kw))


@pytest.fixture(scope="module")
def loop():
    from scara_drake.sim.closed_loop import build_closed_loop

    return build_closed_loop("setpoint3", duration_s=2.0)


@pytest.fixture(scope="module")
def kinematics():
    return ScaraKinematics.from_urdf()


def test_the_ghost_is_the_robot_driven_by_the_reference(loop, kinematics):
    scene, animation = Scene(), Animation()
    t = np.linspace(0.0, 1.0, 1001)
    qa, qb = np.array([0.1, -0.2, 0.12, 0.2]), np.array([0.6, 0.9, 0.05, -0.4])
    q_ref = qa + np.outer(t, qb - qa)
    frames = replay.add_ghost(scene, animation, loop.station, t, q_ref)
    assert frames == 65  # frames 0..64 of 1 s at 64 frames per second
    # the robot's moving links, each geometry translucent (the base stands still: no ghost)
    bodies = {path.split("/")[2] for path in scene.objects}
    assert bodies == {"arm1", "arm2", "quill", "tool"}
    assert all(rgba.a() < 1.0 for _, rgba in scene.objects.values())
    # every frame moves every link; the tool's link is where the reference puts the tool point
    for frame in range(frames):
        assert all((frame, f"{replay.GHOST_PATH}/{b}") in animation.transforms for b in bodies)
    for frame in (0, 32, 64):
        q = qa + (frame / 64.0) * (qb - qa)
        tool = animation.transforms[(frame, f"{replay.GHOST_PATH}/tool")].translation()
        np.testing.assert_allclose(tool, kinematics.forward(q)[0], atol=1e-9)
    # outside the animation the ghost stands at the reference's last pose
    np.testing.assert_allclose(scene.transforms[f"{replay.GHOST_PATH}/tool"].translation(),
                               kinematics.forward(qb)[0], atol=1e-9)


def test_the_ghost_is_a_little_larger_than_the_robot(loop):
    """Where the robot has converged onto its ghost, their faces must not coincide."""
    from pydrake.geometry import Box, Cylinder

    scene = Scene()
    replay.add_ghost(scene, Animation(), loop.station, [0.0, 0.1], np.zeros((2, 4)))
    robot = {(body.name(), name): shape for body, geometries in replay.robot_geometry(loop.station)
             for name, shape, _ in geometries}
    m = replay.GHOST_INFLATION_M
    for path, (shape, _) in scene.objects.items():
        original = robot[tuple(path.split("/")[2:4])]
        if isinstance(shape, Box):
            assert shape.width() == pytest.approx(original.width() + 2 * m)
        if isinstance(shape, Cylinder):
            assert shape.radius() == pytest.approx(original.radius() + m)
            assert shape.length() == pytest.approx(original.length() + 2 * m)


def test_the_trail_is_drawn_as_the_tool_travels(kinematics):
    scene, animation = Scene(), Animation()
    t = np.arange(0.0, 2.0, 1e-3)
    q = np.column_stack([0.5 * np.sin(t), 0.3 + 0.2 * t, 0.1 + 0.0 * t, 0.0 * t])
    p, _ = kinematics.forward(q)
    pieces = replay.add_trail(scene, animation, t, p)
    assert pieces == replay.TRAIL_PIECES
    names = sorted(scene.lines)
    shown = []
    for k, name in enumerate(names):
        assert animation.properties[(0, name, "visible")] is False  # nothing at the start
        (frame,) = [f for (f, path, prop), v in animation.properties.items() if path == name and v is True]
        shown.append(frame)
        points = scene.lines[name][0]
        if k:  # one line: a piece starts where the last one ended
            np.testing.assert_array_equal(points[0], scene.lines[names[k - 1]][0][-1])
        # shown once the tool has reached the piece's last point (the sample's frame)
        last = int(np.nonzero(np.all(p == points[-1], axis=1))[0][0])
        assert frame == max(1, animation.frame(t[last]))
    assert shown == sorted(shown) and shown[-1] == animation.frame(t[-1])
    np.testing.assert_array_equal(scene.lines[names[0]][0][0], p[0])
    np.testing.assert_array_equal(scene.lines[names[-1]][0][-1], p[-1])


def test_publish_replay_ghosts_the_reference_and_trails_the_robot(loop, kinematics):
    """The ghost follows x_ref and the trail x, not the other way round."""
    animation = Animation()
    published = []
    visualizer = SimpleNamespace(StopRecording=lambda: published.append("stop"),
                                 get_mutable_recording=lambda: animation,
                                 PublishRecording=lambda: published.append("publish"))
    fake_loop = SimpleNamespace(visualizer=visualizer, station=loop.station, scenario=loop.scenario)
    t = np.arange(0.0, 1.0, 1e-3)
    q = np.tile([0.1, -0.2, 0.12, 0.2], (len(t), 1))
    q_ref = np.tile([0.5, 0.8, 0.1, 0.6], (len(t), 1))
    scene = Scene()
    replay.publish_replay(scene, fake_loop, t, join(q, 0 * q), join(q_ref, 0 * q_ref))
    assert published == ["stop", "publish"]
    np.testing.assert_allclose(animation.transforms[(10, f"{replay.GHOST_PATH}/tool")].translation(),
                               kinematics.forward(q_ref[0])[0], atol=1e-9)
    trail = np.vstack([points for points, _ in scene.lines.values()])
    np.testing.assert_allclose(trail, np.tile(kinematics.forward(q[0])[0], (len(trail), 1)), atol=1e-12)


def project(points, camera, target, fov_deg, aspect):
    """Image coordinates of ``points`` as fractions of the half-width and half-height."""
    forward = (target - camera) / np.linalg.norm(target - camera)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = np.asarray(points) - camera
    depth = rel @ forward
    tan_v = math.tan(math.radians(fov_deg) / 2)
    return (rel @ right) / depth / (tan_v * aspect), (rel @ up) / depth / tan_v, depth


def test_the_camera_frames_every_point_as_closely_as_it_can():
    rng = np.random.default_rng(0)
    points = rng.uniform([-0.3, -0.2, 0.0], [0.5, 0.6, 0.4], size=(200, 3))
    camera, target = replay.camera_pose(points, fov_deg=45.0, aspect=4 / 3, fill=0.9)
    x, y, depth = project(points, camera, target, 45.0, 4 / 3)
    assert depth.min() > 0  # all in front of the camera
    extent = max(np.abs(x).max(), np.abs(y).max())
    assert extent == pytest.approx(0.9, abs=1e-9)  # inside the fill, and one point on its edge
    closer, _ = replay.camera_pose(points, fov_deg=45.0, aspect=4 / 3, fill=1.0)
    assert np.linalg.norm(closer - target) < np.linalg.norm(camera - target)


def test_frame_robot_keeps_the_whole_run_in_view(loop):
    """The robot at its start and along its reference (setpoint3: staircase steps) stays in
    the view, and is drawn larger than by Meshcat's default camera (measured 5.2x: from
    (3, 0, 1) m, looking at the origin) and by the fixed camera simulate set before (1.9x)."""
    scene = Scene()
    camera, target = replay.frame_robot(scene, loop)
    assert scene.camera["lens"].fov == replay.CAMERA_FOV_DEG
    np.testing.assert_array_equal(scene.camera["pose"][0], camera)
    q_end = loop.trajectory.evaluate(np.array([loop.trajectory.duration]))[0]
    for q in (loop.x0[POSITION_INDICES], np.asarray(q_end).reshape(4)):
        x, y, depth = project(replay.robot_points(loop.station, [q]), camera, target, replay.CAMERA_FOV_DEG,
                              replay.CAMERA_ASPECT)
        assert depth.min() > 0 and np.abs(x).max() <= replay.CAMERA_FILL + 1e-9
        assert np.abs(y).max() <= replay.CAMERA_FILL + 1e-9
    start = replay.robot_points(loop.station, [loop.x0[POSITION_INDICES]])

    def size(camera, target, fov_deg):
        x, y, _ = project(start, np.asarray(camera), np.asarray(target), fov_deg, replay.CAMERA_ASPECT)
        return max(np.ptp(x), np.ptp(y))

    framed = size(camera, target, replay.CAMERA_FOV_DEG)
    assert framed > 3.0 * size([3.0, 0.0, 1.0], [0.0, 0.0, 0.0], 75.0)
    assert framed > 1.5 * size([0.9, -1.0, 0.85], [0.2, 0.0, 0.3], 75.0)
