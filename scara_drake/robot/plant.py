"""The SCARA MultibodyPlant built from the URDF: standalone, or in a diagram with SceneGraph.

The URDF is the single source of physical parameters. A perturbed robot (another mass, a
payload, other friction: a :class:`~scara_drake.robot.parameters.ScaraParameters`) is built from
the same URDF with those values written into its ``<inertial>`` and ``<dynamics>`` elements
(:func:`perturbed_urdf_text`), so the perturbed values are the plant's *defaults*: every
context the plant (or a diagram holding it) creates simulates that robot.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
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

from scara_drake.base.errors import ConfigError, ModelStructureError

# (joint type, axis) of theta1..theta4 as the paper's sign structure needs them (eq. 2-3).
_EXPECTED = (
    (RevoluteJoint, (0.0, 0.0, 1.0)),
    (RevoluteJoint, (0.0, 0.0, 1.0)),
    (PrismaticJoint, (0.0, 0.0, 1.0)),
    (RevoluteJoint, (0.0, 0.0, -1.0)),
)


def default_urdf_path() -> Path:
    """Path of the packaged SCARA URDF (``scara_drake/models/scara.urdf``)."""
    return Path(__file__).resolve().parents[1] / "models" / "scara.urdf"


def _resolve_urdf(urdf) -> Path:
    path = Path(urdf) if urdf is not None else default_urdf_path()
    if path.is_dir():
        raise ModelStructureError(f"URDF {path} is a directory, not a file")
    if not path.exists():
        raise FileNotFoundError(f"URDF file not found: {path}")
    if not path.is_file():
        raise ModelStructureError(f"URDF {path} is not a regular file (a pipe or a device)")
    check_urdf_numbers(path)
    return path


#: the numbers a SCARA URDF may hold, per element and attribute: (low, high, unit, exclusive low).
#: Generous physical ranges: they keep Drake's arithmetic finite (a mass of 1e30 kg leaves an
#: inertia of 0.0 after the shift to the centre of mass) and name the attribute at fault.
URDF_NUMBER_RANGES = {
    ("mass", "value"): (0.0, 1e3, "kg", True),
    ("inertia", "*"): (-1e3, 1e3, "kg m^2", False),
    ("origin", "xyz"): (-100.0, 100.0, "m", False),
    ("origin", "rpy"): (-100.0, 100.0, "rad", False),
    ("axis", "xyz"): (-1e3, 1e3, "", False),
    ("limit", "lower"): (-1e3, 1e3, "rad or m", False),
    ("limit", "upper"): (-1e3, 1e3, "rad or m", False),
    ("limit", "effort"): (0.0, 1e7, "N m or N", False),
    ("limit", "velocity"): (0.0, 1e6, "rad/s or m/s", False),
    ("dynamics", "damping"): (0.0, 1e6, "N m s/rad or N s/m", False),
    ("dynamics", "friction"): (0.0, 1e6, "N m or N", False),
    ("box", "size"): (0.0, 100.0, "m", True),
    ("cylinder", "radius"): (0.0, 100.0, "m", True),
    ("cylinder", "length"): (0.0, 100.0, "m", True),
    ("sphere", "radius"): (0.0, 100.0, "m", True),
    ("mesh", "scale"): (0.0, 1e3, "", True),
    ("gravity", "*"): (-1e3, 1e3, "m/s^2", False),
}
URDF_MAX_BYTES = 16 * 2**20
#: the largest mesh file a URDF may name (Drake reads it whole, to draw it)
MESH_MAX_BYTES = 64 * 2**20


def _check_mesh_file(urdf: Path, filename: str, where: str) -> None:
    """A mesh named by a URDF is a regular file of at most :data:`MESH_MAX_BYTES` (a pipe
    blocked Drake's reader for ever, and a signal then died in Drake's log callback). Paths
    are those Drake opens: absolute, ``file://``, or relative to the URDF's folder; a
    ``package://`` URI and a missing file are Drake's to report."""
    import stat as stat_

    if filename.startswith("package://") or "://" in filename and not filename.startswith("file://"):
        return
    name = filename[len("file://"):] if filename.startswith("file://") else filename
    mesh = Path(name) if Path(name).is_absolute() else urdf.parent / name
    try:
        info = mesh.stat()
    except OSError:
        return
    if not stat_.S_ISREG(info.st_mode):
        raise ModelStructureError(f"URDF {urdf}: <mesh filename=\"{filename}\">{where}: {mesh} is not a regular file "
                                  "(a directory, a pipe or a device)")
    if info.st_size > MESH_MAX_BYTES:
        raise ModelStructureError(f"URDF {urdf}: <mesh filename=\"{filename}\">{where}: {info.st_size} bytes; a mesh "
                                  f"may have at most {MESH_MAX_BYTES // 2**20} MiB")


def check_urdf_numbers(path) -> None:
    """Refuse a URDF that is not UTF-8 XML or holds a number out of its range (table
    :data:`URDF_NUMBER_RANGES`; any other numeric attribute: finite, within +-1e12), or a
    joint whose lower limit is not below its upper one. Raises ModelStructureError naming the
    element, its link or joint, the attribute, the value and the rule. (Drake checks the
    structure after this; these are the numbers it would take as they are.)"""
    from scara_drake.base.numbers import MAX_MAGNITUDE, parse_number

    path = Path(path)
    size = path.stat().st_size
    if size > URDF_MAX_BYTES:
        raise ModelStructureError(f"URDF {path}: {size} bytes; at most {URDF_MAX_BYTES // 2**20} MiB")
    data = path.read_bytes()
    try:
        data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = data[:err.start].count(b"\n") + 1
        raise ModelStructureError(
            f"URDF {path}: line {line} is not UTF-8 text (byte 0x{data[err.start]:02x})") from None
    try:
        root = ET.fromstring(data)
    except ET.ParseError as err:
        raise ModelStructureError(f"URDF {path} could not be parsed: not well-formed XML ({err})") from None

    def owner(element, parents):
        for up in reversed(parents):
            if up.tag in ("link", "joint") and up.get("name"):
                return f" of {up.tag} '{up.get('name')}'"
        return ""

    def walk(element, parents):
        for name, text in element.attrib.items():
            key = (element.tag, name) if (element.tag, name) in URDF_NUMBER_RANGES else (element.tag, "*")
            rule = URDF_NUMBER_RANGES.get(key)
            if rule is None:
                if name in ("name", "filename", "type", "link", "joint", "version", "rgba", "reference", "xmlns"):
                    continue
                parts = str(text).split()
                try:
                    [float(v) for v in parts]
                except ValueError:
                    continue  # not a number: Drake decides
                rule = (-MAX_MAGNITUDE, MAX_MAGNITUDE, "", False)
            lo, hi, unit, open_lo = rule
            where = f"URDF {path}: <{element.tag} {name}>{owner(element, parents)}"
            for value in str(text).split() or [""]:
                parse_number(value, where, lo, hi, open_lo=open_lo, unit=unit, error=ModelStructureError)
        if element.tag == "mesh" and element.get("filename"):
            _check_mesh_file(path, element.get("filename"), owner(element, parents))
        if element.tag == "limit" and parents and parents[-1].tag == "joint":
            lower, upper = element.get("lower"), element.get("upper")
            if lower is not None and upper is not None and not float(lower) < float(upper):
                raise ModelStructureError(
                    f"URDF {path}: joint '{parents[-1].get('name')}' <limit lower=\"{lower}\" upper=\"{upper}\">: "
                    "the lower limit must be below the upper one")
        for child in element:
            walk(child, parents + [element])

    walk(root, [])


def model_uri(file: str) -> str:
    """A model directive's ``file`` as the URI Drake's parser takes: a URI (``package://``,
    ``file://``) as it is, a plain path (absolute, or relative to the working folder) as a
    ``file://`` URI."""
    if "://" in file:
        return file
    return "file://" + str(Path(file).absolute())


def _check_model_file(uri: str, where: str) -> None:
    """A ``file://`` model is a regular file of at most :data:`URDF_MAX_BYTES` (a pipe would
    block Drake's reader for ever); a missing file and ``package://`` are Drake's to report."""
    import stat as stat_

    if not uri.startswith("file://"):
        return
    try:
        info = Path(uri[len("file://"):]).stat()
    except OSError:
        return
    if not stat_.S_ISREG(info.st_mode):
        raise ConfigError(f"{where}: {uri} is not a regular file (a directory, a pipe or a device)")
    if info.st_size > URDF_MAX_BYTES:
        raise ConfigError(f"{where}: {uri}: {info.st_size} bytes; a model file may have at most "
                          f"{URDF_MAX_BYTES // 2**20} MiB")


def add_directives(plant: MultibodyPlant, directives, where: str = "scenario field directives") -> list:
    """Process Drake model directives (a list of ``pydrake.multibody.parsing.ModelDirective``:
    ``add_model``, ``add_weld``, ``add_frame``...) into ``plant``, before it is finalized, with
    ``pydrake.multibody.parsing.ProcessModelDirectives``; returns the added models'
    ``ModelInstanceInfo``. Model files are ``package://`` URIs (Drake's packages, and
    ``package://scara_drake/`` for this package's folder), ``file://`` URIs or paths
    (:func:`model_uri`). Raises ConfigError naming ``where`` and Drake's message."""
    import copy

    from pydrake.multibody.parsing import ModelDirectives, ProcessModelDirectives

    resolved = []
    for i, directive in enumerate(directives):
        directive = copy.deepcopy(directive)
        for name in ("add_model", "add_directives"):
            entry = getattr(directive, name)
            if entry is not None and entry.file:
                entry.file = model_uri(entry.file)
                _check_model_file(entry.file, f"{where}[{i}].{name}.file")
        resolved.append(directive)
    parser = Parser(plant)
    parser.package_map().Add("scara_drake", str(Path(__file__).resolve().parents[1]))
    try:
        return ProcessModelDirectives(ModelDirectives(directives=resolved), plant, parser)
    except (RuntimeError, SystemExit, ValueError) as err:  # Drake's assertions arrive as SystemExit
        raise ConfigError(f"{where}: {_first_line(err)}") from None


def _parse_and_finalize(plant: MultibodyPlant, urdf, params=None, clamp_effort: bool = True,
                        directives=()) -> MultibodyPlant:
    path = _resolve_urdf(urdf)
    parser = Parser(plant)
    parser.SetStrictParsing()  # Drake otherwise only warns, e.g. about a non-physical inertia
    try:
        if params is None:
            (model,) = parser.AddModels(str(path))
        else:
            (model,) = parser.AddModelsFromString(perturbed_urdf_text(params, path), "urdf")
    except (RuntimeError, SystemExit) as err:  # Drake reports malformed XML and bad inertias this way
        raise ModelStructureError(f"URDF {path} could not be parsed: {_first_line(err)}") from None
    children = {plant.get_joint(j).child_body().index() for j in plant.GetJointIndices(model)}
    roots = [b for b in plant.GetBodyIndices(model) if b not in children]
    if len(roots) != 1:
        raise ModelStructureError(f"URDF {path} must have exactly one root link, found {len(roots)}")
    if not clamp_effort:  # the caller clamps the command itself (the station's actuator stage)
        for index in plant.GetJointActuatorIndices():  # (the per-instance list is empty before Finalize)
            plant.get_mutable_joint_actuator(index).set_effort_limit(np.inf)
    try:  # Drake's assertions arrive as SystemExit: an API raises what a caller can catch
        plant.WeldFrames(plant.world_frame(), plant.get_body(roots[0]).body_frame())
    except (RuntimeError, SystemExit) as err:
        raise ModelStructureError(f"URDF {path} could not be built into a plant: {_first_line(err)}") from None
    if directives:  # a user's models in the robot's world (a table, a fixture, a payload...)
        add_directives(plant, directives)
    try:
        plant.Finalize()
    except (RuntimeError, SystemExit) as err:
        what = f"URDF {path}" + (" with the scenario's directives" if directives else "")
        raise ModelStructureError(f"{what} could not be built into a plant: {_first_line(err)}") from None
    scara_joints(plant, where=f"URDF {path}", instance=model)
    return plant


def scara_instance(plant: MultibodyPlant):
    """The SCARA's model instance in ``plant``: the owner of its first moving joint (the SCARA
    is parsed first, so its coordinates come first; directives add other models after it)."""
    moving = [plant.get_joint(j) for j in plant.GetJointIndices() if plant.get_joint(j).num_velocities() > 0]
    if not moving:
        raise ModelStructureError("plant: no moving joint (expected the SCARA's theta1..theta4)")
    return min(moving, key=lambda j: j.velocity_start()).model_instance()


def scara_joints(plant: MultibodyPlant, where: str = "plant", instance=None) -> list:
    """The four joints theta1..theta4, validated against the structure of eq. (1)-(3).

    Checks: four single-DOF joints forming the serial chain shoulder -> elbow -> quill
    -> wrist, of types revolute/revolute/prismatic/revolute with axes +z/+z/+z/-z,
    each actuated, and with generalized coordinates in the paper's order (q index i
    for theta_{i+1}), so that :mod:`scara_drake.base.state` can map states exactly.
    """
    if instance is None:
        instance = scara_instance(plant)
    joints = [plant.get_joint(j) for j in plant.GetJointIndices(instance)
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


def _first_line(err) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def make_plant(urdf=None, time_step: float = 0.0, params=None) -> MultibodyPlant:
    """A finalized standalone SCARA MultibodyPlant (no SceneGraph).

    For linearization (``FirstOrderTaylorApproximation``), autodiff (``ToAutoDiffXd``)
    and direct dynamics queries. ``urdf=None`` uses the packaged URDF; ``time_step=0``
    gives a continuous-time plant; ``params`` (a ScaraParameters) makes its masses,
    inertias and friction the plant's defaults (:func:`perturbed_urdf_text`).
    """
    if not time_step >= 0:
        raise ConfigError(f"time_step = {time_step!r}: must be >= 0 (0 = continuous)")
    plant = MultibodyPlant(time_step)
    if time_step > 0:
        plant.SetUseSampledOutputPorts(False)  # so a discrete plant can be linearized
    return _parse_and_finalize(plant, urdf, params)


def add_scara_plant(builder, urdf=None, time_step: float = 0.0, params=None, clamp_effort: bool = True,
                    directives=()):
    """Add the SCARA plant and a SceneGraph to ``builder``; returns ``(plant, scene_graph)``.

    ``params`` as in :func:`make_plant`: the plant's defaults are that robot. With
    ``clamp_effort=False`` the plant does not clamp its actuation to the URDF's effort limits
    (the station clamps the command in its actuator stage, so that the external forces summed
    into the plant's actuation are not clamped with it). ``directives``: Drake model
    directives of other models in the robot's world, processed before the plant is finalized
    (:func:`add_directives`); the SCARA keeps its instance and the first coordinates
    (:func:`scara_instance`)."""
    if not time_step >= 0:
        raise ConfigError(f"time_step = {time_step!r}: must be >= 0 (0 = continuous)")
    # the plant is made here and handed over: pydrake 1.51's AddMultibodyPlantSceneGraph(builder,
    # time_step) makes it in C++ with an owner that never deletes it, so every build kept a whole
    # plant (~0.13 MB, 26 MiB over 200 simulate() calls); handed a plant, the diagram frees it
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, MultibodyPlant(time_step))
    plant.set_name("scara_plant")
    _parse_and_finalize(plant, urdf, params, clamp_effort, directives)
    return plant, scene_graph


def link_inertias(plant: MultibodyPlant, params=None) -> list:
    """Per joint theta1..theta4: (mass, centre of mass, central inertia 3x3 in the body frame)
    of its child link, as the plant's defaults hold them, or with the masses, vertical
    inertias I of ``params`` (the URDF's ixx, iyy kept, raised to I/2 if needed so the
    inertia stays physical: they do not enter the dynamics, all joint axes being vertical).
    Centres of mass are geometry and stay the URDF's."""
    out = []
    for k, joint in enumerate(scara_joints(plant)):
        body = joint.child_body()
        com = np.array(body.default_com())
        m = body.default_mass()
        inertia_o = body.default_rotational_inertia().CopyToFullMatrix3()
        inertia_cm = inertia_o - m * (np.dot(com, com) * np.eye(3) - np.outer(com, com))
        if params is not None:
            m = float(params.m[k])
            inertia_cm[2, 2] = params.I[k]
            inertia_cm[0, 0] = max(inertia_cm[0, 0], 0.5 * params.I[k])
            inertia_cm[1, 1] = max(inertia_cm[1, 1], 0.5 * params.I[k])
        out.append((m, com, inertia_cm))
    return out


def _check_geometry(plant, params, where: str) -> None:
    """Lengths and centres of mass are the URDF's geometry: ``params`` must agree with them."""
    joints = scara_joints(plant)
    l = (joints[1].frame_on_parent().GetFixedPoseInBodyFrame().translation()[0],
         joints[2].frame_on_parent().GetFixedPoseInBodyFrame().translation()[0])
    d = (joints[0].child_body().default_com()[0], joints[1].child_body().default_com()[0])
    if not (np.allclose(params.l, l, rtol=0, atol=1e-12) and np.allclose(params.d, d, rtol=0, atol=1e-12)):
        raise ConfigError(
            f"{where}: lengths l={tuple(params.l)} and centres of mass d={tuple(params.d)} differ from "
            f"the URDF's l={tuple(map(float, l))}, d={tuple(map(float, d))}; geometry cannot be perturbed, "
            "write a URDF with that geometry instead")


def perturbed_urdf_text(params, urdf=None) -> str:
    """The URDF's text with the masses, vertical inertias and friction of ``params``.

    Each moving link's ``<inertial>`` is rewritten about its (unchanged) centre of mass in
    the link frame, with the inertia of :func:`link_inertias`; each joint's
    ``<dynamics damping>`` becomes ``params.b``. Relative mesh paths are made absolute, so
    the text parses from a string. Raises ConfigError if ``params`` changes the geometry.
    """
    path = _resolve_urdf(urdf)
    nominal = make_plant(path)
    _check_geometry(nominal, params, "perturbed robot")
    joints = scara_joints(nominal)
    tree = ET.parse(path)
    root = tree.getroot()
    links = {e.get("name"): e for e in root.findall("link")}
    joint_elements = {e.get("name"): e for e in root.findall("joint")}  # not a <transmission>'s <joint>
    for joint, b, (m, com, inertia) in zip(joints, params.b, link_inertias(nominal, params)):
        link = links[joint.child_body().name()]
        for old in link.findall("inertial"):
            link.remove(old)
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "origin", xyz=" ".join(repr(float(v)) for v in com), rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=repr(float(m)))
        ET.SubElement(inertial, "inertia", **{
            name: repr(float(inertia[i, j])) for name, (i, j) in
            (("ixx", (0, 0)), ("ixy", (0, 1)), ("ixz", (0, 2)), ("iyy", (1, 1)), ("iyz", (1, 2)), ("izz", (2, 2)))})
        element = joint_elements[joint.name()]
        dynamics = element.find("dynamics")
        if dynamics is None:
            dynamics = ET.SubElement(element, "dynamics")
        dynamics.set("damping", repr(float(b)))
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if name and "://" not in name and not Path(name).is_absolute():
            mesh.set("filename", str((path.parent / name).resolve()))
    return ET.tostring(root, encoding="unicode")


def apply_parameters(plant: MultibodyPlant, plant_context, params) -> None:
    """Write a (perturbed) :class:`~scara_drake.robot.parameters.ScaraParameters` into a plant context.

    Masses, vertical inertias and joint damping become the context's parameters, so the
    simulated robot can differ from the nominal model the controllers use. Lengths and
    centre-of-mass positions are geometry and stay those of the URDF; changing them needs
    a different URDF. (To make a perturbed robot the plant's default instead, build the plant
    with ``params``: :func:`make_plant`, :func:`add_scara_plant`.)
    """
    _check_geometry(plant, params, "apply_parameters")
    for joint, b, (m, com, inertia) in zip(scara_joints(plant), params.b, link_inertias(plant, params)):
        spatial = SpatialInertia.MakeFromCentralInertia(
            m, com, RotationalInertia(inertia[0, 0], inertia[1, 1], inertia[2, 2],
                                      inertia[0, 1], inertia[0, 2], inertia[1, 2]))
        joint.child_body().SetSpatialInertiaInBodyFrame(plant_context, spatial)
        joint.SetDampingVector(plant_context, [float(b)])
