"""What a run's Meshcat view and its ``replay.html`` show besides the recorded robot.

``simulate(..., meshcat=...)`` records the robot with Drake's MeshcatVisualizer; this module
adds, to the same recording (a ``MeshcatAnimation``, played by the page's own player):

* **the reference as a ghost** (:data:`GHOST_PATH`): a translucent copy of the robot's moving
  links, driven by the reference the controller was given, so the tracking error is seen as
  the gap between the robot and its ghost. Its colour is a pale neutral one: where it covers
  the robot (once the robot has converged onto it) the robot's colours keep their hue;
* **the tool's trail** (:data:`TRAIL_PATH`): the path of the tool point, drawn as it is
  travelled (pieces of line made visible frame by frame: an animation holds transforms and
  properties, not new geometry);

and :func:`frame_robot` points the camera at the robot: Meshcat's default camera looks at the
origin from 3 m, where the robot fills a tenth of the view.

The ghost's geometry is the robot's own (the station's SceneGraph, illustration role), so a
changed URDF is ghosted as it is drawn.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.geometry import Box, Capsule, Cylinder, Ellipsoid, Rgba, Role, Sphere

from scara_drake.base.state import POSITION_INDICES

GHOST_PATH = "/reference_ghost"
TRAIL_PATH = "/tool_trail"
#: pale and nearly neutral: over the robot it lightens its colours without changing their hue
GHOST_RGBA = Rgba(0.92, 0.94, 1.0, 0.4)
#: the teleop session's trail colour (magenta: no material of the robot is near its hue)
TRAIL_RGBA = Rgba(0.85, 0.1, 0.6, 1.0)
#: the trail is this many pieces of line at most, each shown once the tool has travelled it
#: (every piece is one more object for the page to load: 200 made headless Chromium's first
#: picture of a 2 s replay take minutes on a loaded machine)
TRAIL_PIECES = 60
#: points per piece at most (a 1 h run stays a few thousand vertices)
TRAIL_POINTS_PER_PIECE = 50
#: the ghost is this much larger than the robot on every side [m]: where the two coincide,
#: the ghost's faces lie outside the robot's instead of flickering through them
GHOST_INFLATION_M = 0.0015
#: the camera's vertical field of view [deg]: Meshcat's default, 75, seen from the distance
#: that frames a robot of 0.6 m, bends its arms like a fish-eye lens
CAMERA_FOV_DEG = 45.0
#: the narrowest window the framing is made for (width / height; 1024 x 768 is 4:3)
CAMERA_ASPECT = 4.0 / 3.0
#: the share of the half-height (and half-width) of the view the robot may use
CAMERA_FILL = 0.9
#: where the camera looks from: azimuth from +x toward +y, elevation above the horizontal [deg]
CAMERA_AZIMUTH_DEG = -40.0
CAMERA_ELEVATION_DEG = 24.0


def robot_geometry(station):
    """[(body, [(geometry name, shape, X_BG)])] of the robot's bodies with illustration
    geometry, from the station's SceneGraph."""
    plant, inspector = station.plant, station.scene_graph.model_inspector()
    out = []
    for index in plant.GetBodyIndices(plant.GetModelInstanceByName("scara")):
        frame_id = plant.GetBodyFrameIdIfExists(index)
        if frame_id is None:
            continue
        geometries = [(inspector.GetName(gid).split("::")[-1], inspector.GetShape(gid), inspector.GetPoseInFrame(gid))
                      for gid in inspector.GetGeometries(frame_id, Role.kIllustration)]
        if geometries:
            out.append((plant.get_body(index), geometries))
    return out


def _corners(shape) -> np.ndarray:
    """Corners of the shape's bounding box in its own frame (8 x 3); the origin for a shape
    whose extent is not known here (a mesh: its frame still frames it roughly)."""
    if isinstance(shape, Box):
        half = np.array([shape.width(), shape.depth(), shape.height()]) / 2
    elif isinstance(shape, Cylinder):
        half = np.array([shape.radius(), shape.radius(), shape.length() / 2])
    elif isinstance(shape, Sphere):
        half = np.full(3, shape.radius())
    elif isinstance(shape, Capsule):
        half = np.array([shape.radius(), shape.radius(), shape.length() / 2 + shape.radius()])
    elif isinstance(shape, Ellipsoid):
        half = np.array([shape.a(), shape.b(), shape.c()])
    else:
        return np.zeros((1, 3))
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    return signs * half


def inflated(shape, margin: float):
    """``shape`` grown by ``margin`` on every side (a mesh or another shape: as it is)."""
    if isinstance(shape, Box):
        return Box(shape.width() + 2 * margin, shape.depth() + 2 * margin, shape.height() + 2 * margin)
    if isinstance(shape, Cylinder):
        return Cylinder(shape.radius() + margin, shape.length() + 2 * margin)
    if isinstance(shape, Sphere):
        return Sphere(shape.radius() + margin)
    if isinstance(shape, Capsule):
        return Capsule(shape.radius() + margin, shape.length())
    if isinstance(shape, Ellipsoid):
        return Ellipsoid(shape.a() + margin, shape.b() + margin, shape.c() + margin)
    return shape


def _body_poses(plant, context, instance, bodies, q):
    plant.SetPositions(context, instance, np.asarray(q, dtype=float))
    return [plant.EvalBodyPoseInWorld(context, body) for body, _ in bodies]


def robot_points(station, q_samples) -> np.ndarray:
    """World points of the robot's geometry (bounding-box corners) at every joint position
    of ``q_samples`` (k x 4, the joints in the paper's and the plant's order), (n x 3)."""
    plant = station.plant
    context = plant.CreateDefaultContext()
    instance = plant.GetModelInstanceByName("scara")
    bodies = robot_geometry(station)
    points = []
    for q in np.atleast_2d(q_samples):
        for (_, geometries), X_WB in zip(bodies, _body_poses(plant, context, instance, bodies, q)):
            for _, shape, X_BG in geometries:
                X_WG = X_WB.multiply(X_BG)
                points.append((X_WG.rotation().matrix() @ _corners(shape).T).T + X_WG.translation())
    return np.vstack(points) if points else np.zeros((1, 3))


def camera_pose(points, fov_deg: float = CAMERA_FOV_DEG, aspect: float = CAMERA_ASPECT, fill: float = CAMERA_FILL,
                azimuth_deg: float = CAMERA_AZIMUTH_DEG, elevation_deg: float = CAMERA_ELEVATION_DEG):
    """(camera position, target) in the world [m] of a perspective camera looking at the
    middle of ``points`` from the given azimuth and elevation, as close as it can be with
    every point inside ``fill`` of the half-height and half-width of a view ``aspect`` wide
    and ``fov_deg`` high."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    target = 0.5 * (points.min(axis=0) + points.max(axis=0))
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    back = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])  # target -> camera
    forward = -back
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    tan_v = fill * math.tan(math.radians(fov_deg) / 2)
    tan_h = tan_v * aspect
    rel = points - target
    # a point at (x, y) in the image plane and depth D - rel.back is inside when |x| <= tan_h depth
    distance = np.max(np.concatenate([rel @ back + np.abs(rel @ right) / tan_h, rel @ back + np.abs(rel @ up) / tan_v]))
    distance = max(float(distance), 0.05)
    return target + distance * back, target


def frame_robot(meshcat, loop, samples: int = 50) -> tuple:
    """Point ``meshcat``'s camera at the robot of ``loop`` (a ClosedLoop) over its run: the
    robot at its initial position and along its reference (``samples`` points in time), so
    the whole motion stays in view. Returns (camera position, target)."""
    q = [np.asarray(loop.x0)[POSITION_INDICES]]
    trajectory = getattr(loop, "trajectory", None)
    if trajectory is not None and getattr(trajectory, "duration", None):
        q_ref, _, _ = trajectory.evaluate(np.linspace(0.0, float(trajectory.duration), samples))
        q += list(np.atleast_2d(q_ref))
    camera, target = camera_pose(robot_points(loop.station, np.array(q)))
    meshcat.SetCamera(meshcat.PerspectiveCamera(fov=CAMERA_FOV_DEG, near=0.01, far=100.0))
    meshcat.SetCameraPose(camera_in_world=camera, target_in_world=target)
    return camera, target


def _frames(animation, t_end: float):
    """(frame numbers, their times [s]) of ``animation`` from its start to ``t_end``."""
    frames = np.arange(animation.frame(float(t_end)) + 1)
    return frames, animation.start_time() + frames / animation.frames_per_second()


def add_ghost(meshcat, animation, station, t, q_ref, rgba: Rgba = GHOST_RGBA, path: str = GHOST_PATH) -> int:
    """The robot's moving links at ``q_ref`` (samples at the times ``t``, interpolated) as a
    translucent ghost: objects under ``path``, a transform per body and animation frame, and
    the last reference pose as the scene's own (what a viewer shows outside the animation).
    Returns the number of frames."""
    plant = station.plant
    context = plant.CreateDefaultContext()
    instance = plant.GetModelInstanceByName("scara")
    welded = {b.index() for b in plant.GetBodiesWeldedTo(plant.world_body())}
    bodies = [(body, geometries) for body, geometries in robot_geometry(station) if body.index() not in welded]
    for body, geometries in bodies:
        for name, shape, X_BG in geometries:
            meshcat.SetObject(f"{path}/{body.name()}/{name}", inflated(shape, GHOST_INFLATION_M), rgba)
            meshcat.SetTransform(f"{path}/{body.name()}/{name}", X_BG)
    t = np.asarray(t, dtype=float)
    q_ref = np.asarray(q_ref, dtype=float)
    frames, times = _frames(animation, float(t[-1]))
    q_frames = np.column_stack([np.interp(times, t, q_ref[:, j]) for j in range(q_ref.shape[1])])
    for frame, q in zip(frames, q_frames):
        for (body, _), X_WB in zip(bodies, _body_poses(plant, context, instance, bodies, q)):
            animation.SetTransform(int(frame), f"{path}/{body.name()}", X_WB)
    for (body, _), X_WB in zip(bodies, _body_poses(plant, context, instance, bodies, q_frames[-1])):
        meshcat.SetTransform(f"{path}/{body.name()}", X_WB)
    return len(frames)


def add_trail(meshcat, animation, t, p, rgba: Rgba = TRAIL_RGBA, path: str = TRAIL_PATH,
              pieces: int = TRAIL_PIECES) -> int:
    """The tool point's path ``p`` (samples at the times ``t``, n x 3 [m]) as pieces of line
    under ``path``, each hidden at the start of the animation and shown from the frame at
    which the tool has travelled it; all shown outside the animation. Returns the number of
    pieces."""
    t = np.asarray(t, dtype=float)
    p = np.asarray(p, dtype=float)
    n = len(t)
    if n < 2:
        return 0
    edges = np.unique(np.linspace(0, n - 1, min(pieces, n - 1) + 1).astype(int))
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        index = np.unique(np.linspace(a, b, min(TRAIL_POINTS_PER_PIECE, b - a + 1)).astype(int))
        piece = f"{path}/{k:04d}"
        meshcat.SetLine(piece, p[index].T, 3.0, rgba)
        animation.SetProperty(0, piece, "visible", False)
        animation.SetProperty(max(animation.frame(float(t[b])), 1), piece, "visible", True)
    return len(edges) - 1


def publish_replay(meshcat, loop, t, x, x_ref) -> None:
    """End the recording of a run and publish it with the reference's ghost and the tool's
    trail (``t``, ``x``, ``x_ref``: the run's samples, the paper's state order)."""
    from scara_drake.robot.kinematics import ScaraKinematics

    visualizer = loop.visualizer
    visualizer.StopRecording()
    animation = visualizer.get_mutable_recording()
    x, x_ref = np.asarray(x), np.asarray(x_ref)
    add_ghost(meshcat, animation, loop.station, t, x_ref[:, POSITION_INDICES])
    tool, _ = ScaraKinematics.from_urdf(loop.scenario.robot.urdf).forward(x[:, POSITION_INDICES])
    add_trail(meshcat, animation, t, tool)
    visualizer.PublishRecording()
