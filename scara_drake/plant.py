"""The SCARA MultibodyPlant built from the URDF: standalone, or in a diagram with SceneGraph."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import (
    PrismaticJoint,
    RevoluteJoint,
    RotationalInertia,
    SpatialInertia,
)

from scara_drake.parameters import ModelStructureError, default_urdf_path

# (joint type, axis) of theta1..theta4 as the paper's sign structure needs them (eq. 2-3).
_EXPECTED = (
    (RevoluteJoint, (0.0, 0.0, 1.0)),
    (RevoluteJoint, (0.0, 0.0, 1.0)),
    (PrismaticJoint, (0.0, 0.0, 1.0)),
    (RevoluteJoint, (0.0, 0.0, -1.0)),
)


def _resolve_urdf(urdf) -> Path:
    path = Path(urdf) if urdf is not None else default_urdf_path()
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    return path


def _parse_and_finalize(plant: MultibodyPlant, urdf) -> MultibodyPlant:
    path = _resolve_urdf(urdf)
    parser = Parser(plant)
    parser.SetStrictParsing()  # Drake otherwise only warns, e.g. about a non-physical inertia
    try:
        (model,) = parser.AddModels(str(path))
    except RuntimeError as err:  # Drake reports malformed XML and bad inertias this way.
        raise ModelStructureError(f"URDF {path} could not be parsed: {err}") from err
    children = {plant.get_joint(j).child_body().index() for j in plant.GetJointIndices(model)}
    roots = [b for b in plant.GetBodyIndices(model) if b not in children]
    if len(roots) != 1:
        raise ModelStructureError(f"URDF {path} must have exactly one root link, found {len(roots)}")
    plant.WeldFrames(plant.world_frame(), plant.get_body(roots[0]).body_frame())
    plant.Finalize()
    scara_joints(plant, where=f"URDF {path}")
    return plant


def scara_joints(plant: MultibodyPlant, where: str = "plant") -> list:
    """The four joints theta1..theta4, validated against the structure of eq. (1)-(3).

    Checks: four single-DOF joints forming the serial chain shoulder -> elbow -> quill
    -> wrist, of types revolute/revolute/prismatic/revolute with axes +z/+z/+z/-z,
    each actuated, and with generalized coordinates in the paper's order (q index i
    for theta_{i+1}), so that :mod:`scara_drake.state` can map states exactly.
    """
    joints = [plant.get_joint(j) for j in plant.GetJointIndices()
              if plant.get_joint(j).num_velocities() > 0]
    if len(joints) != 4:
        names = [j.name() for j in joints]
        raise ModelStructureError(f"{where}: expected 4 moving joints (theta1..theta4), found {names}")
    joints.sort(key=lambda j: j.position_start())
    for i, (joint, (kind, axis)) in enumerate(zip(joints, _EXPECTED)):
        if not isinstance(joint, kind) or joint.num_positions() != 1:
            raise ModelStructureError(
                f"{where}: joint {i + 1} '{joint.name()}' must be {kind.__name__}, "
                f"is {type(joint).__name__}")
        if not np.allclose(joint.frame_on_parent().GetFixedPoseInBodyFrame().rotation().matrix(),
                           np.eye(3), atol=1e-12) or not np.allclose(
                joint.frame_on_child().GetFixedPoseInBodyFrame().rotation().matrix(),
                np.eye(3), atol=1e-12):
            raise ModelStructureError(
                f"{where}: joint {i + 1} '{joint.name()}' must not be rotated (rpy = 0)")
        if not np.allclose(joint.frame_on_child().GetFixedPoseInBodyFrame().translation(), 0, atol=1e-12):
            raise ModelStructureError(
                f"{where}: joint {i + 1} '{joint.name()}' child frame must be the link origin")
        joint_axis = joint.translation_axis() if kind is PrismaticJoint else joint.revolute_axis()
        if not np.allclose(joint_axis, axis):
            raise ModelStructureError(
                f"{where}: joint {i + 1} '{joint.name()}' axis must be {axis} (the paper's sign convention)")
        if joint.position_start() != i:
            raise ModelStructureError(f"{where}: joint '{joint.name()}' must be generalized coordinate {i}")
        if i > 0 and joint.parent_body().index() != joints[i - 1].child_body().index():
            raise ModelStructureError(f"{where}: joint '{joint.name()}' must follow '{joints[i - 1].name()}'")
    actuated = {plant.get_joint_actuator(a).joint().index(): plant.get_joint_actuator(a).input_start()
                for a in plant.GetJointActuatorIndices()}
    for i, joint in enumerate(joints):
        if actuated.get(joint.index()) != i:
            raise ModelStructureError(
                f"{where}: joint '{joint.name()}' needs an actuator (URDF <transmission>) at input {i}")
    return joints


def make_plant(urdf=None, time_step: float = 0.0) -> MultibodyPlant:
    """A finalized standalone SCARA MultibodyPlant (no SceneGraph).

    For linearization (``FirstOrderTaylorApproximation``), autodiff (``ToAutoDiffXd``)
    and direct dynamics queries. ``urdf=None`` uses the packaged URDF; ``time_step=0``
    gives a continuous-time plant.
    """
    if not time_step >= 0:
        raise ValueError(f"time_step = {time_step!r}: must be >= 0 (0 = continuous)")
    plant = MultibodyPlant(time_step)
    if time_step > 0:
        plant.SetUseSampledOutputPorts(False)  # so a discrete plant can be linearized
    return _parse_and_finalize(plant, urdf)


def add_scara_plant(builder, urdf=None, time_step: float = 0.0):
    """Add the SCARA plant and a SceneGraph to ``builder``; returns ``(plant, scene_graph)``."""
    if not time_step >= 0:
        raise ValueError(f"time_step = {time_step!r}: must be >= 0 (0 = continuous)")
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step)
    plant.set_name("scara_plant")
    _parse_and_finalize(plant, urdf)
    return plant, scene_graph


def apply_parameters(plant: MultibodyPlant, plant_context, params) -> None:
    """Write a (perturbed) :class:`ScaraParameters` into a plant context.

    Masses, vertical inertias and joint damping become the context's parameters, so the
    simulated robot can differ from the nominal model the controllers use. Lengths and
    centre-of-mass positions are geometry and stay those of the URDF; changing them needs
    a different URDF.
    """
    from scara_drake.parameters import ScaraParameters

    geometry = ScaraParameters.from_plant(plant)
    if not (np.allclose(params.l, geometry.l, rtol=0, atol=1e-12)
            and np.allclose(params.d, geometry.d, rtol=0, atol=1e-12)):
        raise ValueError(
            f"apply_parameters: lengths l={params.l} and centres of mass d={params.d} differ from "
            f"the plant's l={geometry.l}, d={geometry.d}; geometry cannot change in a context, "
            "build the plant from a URDF with that geometry instead")
    joints = scara_joints(plant)
    for k, joint in enumerate(joints):
        body = joint.child_body()
        com = body.default_com()
        inertia_o = body.default_rotational_inertia().CopyToFullMatrix3()
        m0 = body.default_mass()
        shift0 = m0 * (np.dot(com, com) * np.eye(3) - np.outer(com, com))
        inertia_cm = inertia_o - shift0
        # Keep the URDF's ixx, iyy (they do not enter the dynamics); set izz.
        inertia_cm[2, 2] = params.I[k]
        inertia_cm[0, 0] = max(inertia_cm[0, 0], 0.5 * params.I[k])
        inertia_cm[1, 1] = max(inertia_cm[1, 1], 0.5 * params.I[k])
        m = params.m[k]
        spatial = SpatialInertia.MakeFromCentralInertia(
            m, com, RotationalInertia(inertia_cm[0, 0], inertia_cm[1, 1], inertia_cm[2, 2],
                                      inertia_cm[0, 1], inertia_cm[0, 2], inertia_cm[1, 2]))
        body.SetSpatialInertiaInBodyFrame(plant_context, spatial)
        joint.SetDampingVector(plant_context, [params.b[k]])
