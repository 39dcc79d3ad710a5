"""Physical parameters of the SCARA robot, read from the URDF (the single source).

The paper (Rigatos et al., Robotica 2023, eq. 2-3) writes the dynamics with five lumped
constants p1..p5; :attr:`ScaraParameters.p` gives them, corrected (see docs/ERRATA.md,
entries E1-E3).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from scara_drake.base.errors import ConfigError, ModelStructureError
from scara_drake.robot.plant import default_urdf_path, make_plant, scara_joints

#: Joint names in the paper's order theta1..theta4 (eq. 1) as written in the packaged URDF.
JOINT_NAMES = ("shoulder", "elbow", "quill", "wrist")

_FOUR = ("m", "I", "b", "q_lower", "q_upper", "v_limit", "effort_limit")
_TWO = ("l", "d")


__all__ = ["JOINT_NAMES", "ModelStructureError", "ScaraParameters", "default_urdf_path"]


@dataclass(frozen=True)
class ScaraParameters:
    """Masses, geometry, inertias, friction and limits of the 4-DOF SCARA robot.

    Units are SI. Index ``i`` of a 4-tuple is joint/link ``i+1`` of the paper:
    arm 1, arm 2, quill, tool.

    Attributes:
        m: link masses m1..m4 [kg].
        l: arm lengths l1, l2 [m] (joint-to-joint distances).
        d: centre-of-mass distances d1, d2 of the arms from their proximal joint [m].
        I: moments of inertia I1..I4 about the vertical axis through each link's
            centre of mass [kg m^2] (the paper's I_i = m_i kappa_i^2).
        b: viscous friction b1..b4 (N m s/rad for revolute joints, N s/m for the quill).
        g: gravitational acceleration g-bar [m/s^2].
        q_lower, q_upper: joint position limits [rad, rad, m, rad].
        v_limit: joint speed limits (informative; not enforced by the plant).
        effort_limit: actuator limits [N m, N m, N, N m]; the plant clamps to these.
    """

    m: tuple
    l: tuple
    d: tuple
    I: tuple  # noqa: E741 - the paper's symbol
    b: tuple
    g: float = 9.81
    q_lower: tuple = (-np.inf,) * 4
    q_upper: tuple = (np.inf,) * 4
    v_limit: tuple = (np.inf,) * 4
    effort_limit: tuple = (np.inf,) * 4

    def __post_init__(self):
        for name in _FOUR + _TWO:
            value = tuple(float(v) for v in np.ravel(getattr(self, name)))
            n = 4 if name in _FOUR else 2
            if len(value) != n:
                raise ConfigError(f"ScaraParameters.{name} must have {n} entries, got {len(value)}")
            if any(np.isnan(v) for v in value):
                raise ConfigError(f"ScaraParameters.{name} = {value} contains NaN")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "g", float(self.g))
        checks = [
            ("m", lambda v: v > 0 and np.isfinite(v), "masses must be finite and > 0"),
            ("I", lambda v: v > 0 and np.isfinite(v), "inertias must be finite and > 0"),
            ("l", lambda v: v > 0 and np.isfinite(v), "lengths must be finite and > 0"),
            ("d", lambda v: v >= 0 and np.isfinite(v), "centre-of-mass distances must be >= 0"),
            ("b", lambda v: v >= 0 and np.isfinite(v), "friction coefficients must be >= 0"),
            ("effort_limit", lambda v: v > 0, "effort limits must be > 0"),
            ("v_limit", lambda v: v > 0, "speed limits must be > 0"),
        ]
        for name, ok, rule in checks:
            for i, v in enumerate(getattr(self, name)):
                if not ok(v):
                    raise ConfigError(f"ScaraParameters.{name}[{i}] = {v!r}: {rule}")
        if not (np.isfinite(self.g) and self.g >= 0):
            raise ConfigError(f"ScaraParameters.g = {self.g!r}: gravity must be finite and >= 0")
        for i, (lo, hi) in enumerate(zip(self.q_lower, self.q_upper)):
            if not lo < hi:
                raise ConfigError(
                    f"joint {i + 1} limits [{lo}, {hi}]: the lower limit must be below the upper one"
                )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(cls, path=None) -> "ScaraParameters":
        """Read the parameters from a SCARA URDF (``None``: the packaged one).

        Drake's parser reads the file, so the values are exactly those the
        MultibodyPlant simulates. Raises :class:`ModelStructureError` when the URDF is
        not the serial shoulder/elbow/quill/wrist chain with vertical axes that the
        paper's model (eq. 1-3) describes, and ``FileNotFoundError`` when it is missing.
        """
        return cls.from_plant(make_plant(path), where="URDF " + str(path or default_urdf_path()))

    @classmethod
    def from_plant(cls, plant, where: str = "plant") -> "ScaraParameters":
        """Read the parameters from a finalized SCARA MultibodyPlant's default values."""
        joints = scara_joints(plant, where=where)
        bodies = [j.child_body() for j in joints]

        def pose_in_parent(joint):
            return joint.frame_on_parent().GetFixedPoseInBodyFrame()

        def com_and_izz(body):
            m = body.default_mass()
            com = body.default_com()
            inertia_o = body.default_rotational_inertia().CopyToFullMatrix3()
            # Shift the inertia from the body origin to the centre of mass.
            shift = m * (np.dot(com, com) * np.eye(3) - np.outer(com, com))
            return m, com, (inertia_o - shift)[2, 2]

        data = [com_and_izz(b) for b in bodies]
        p_j2 = pose_in_parent(joints[1]).translation()
        p_j3 = pose_in_parent(joints[2]).translation()
        p_j4 = pose_in_parent(joints[3]).translation()
        tol = 1e-9
        if abs(p_j2[1]) > tol or abs(p_j3[1]) > tol:
            raise ModelStructureError(
                f"{where}: the elbow and quill joints must lie on the arms' x axes (y = 0)")
        if np.hypot(p_j4[0], p_j4[1]) > tol:
            raise ModelStructureError(f"{where}: the wrist joint must lie on the quill axis")
        for k, (_, com, _) in enumerate(data):
            off_axis = abs(com[1]) if k < 2 else np.hypot(com[0], com[1])
            if off_axis > tol:
                raise ModelStructureError(
                    f"{where}: the centre of mass of link '{bodies[k].name()}' is {off_axis:.3g} m "
                    "off the line the paper's model assumes (arm x axis, or the quill axis)")
        actuators = [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices()]
        effort = {a.joint().index(): a.effort_limit() for a in actuators}
        return cls(
            m=[d[0] for d in data],
            l=(p_j2[0], p_j3[0]),
            d=(data[0][1][0], data[1][1][0]),
            I=[d[2] for d in data],
            b=[j.default_damping_vector()[0] for j in joints],
            g=-plant.gravity_field().gravity_vector()[2],
            q_lower=[j.position_lower_limits()[0] for j in joints],
            q_upper=[j.position_upper_limits()[0] for j in joints],
            v_limit=[j.velocity_upper_limits()[0] for j in joints],
            effort_limit=[effort.get(j.index(), np.inf) for j in joints],
        )

    # ------------------------------------------------------------------ derived values
    @property
    def q_mid(self) -> np.ndarray:
        """Joint positions at the middle of the joint ranges (0 for a joint without limits):
        the nominal point of the default gains."""
        lo, hi = np.array(self.q_lower), np.array(self.q_upper)
        with np.errstate(invalid="ignore"):
            mid = 0.5 * (lo + hi)
        return np.where(np.isfinite(mid), mid, 0.0)

    @property
    def p(self) -> np.ndarray:
        """p1..p5 of eq. (2)-(3), corrected (docs/ERRATA.md E1, E2).

        p1 = sum(I) + m1 d1^2 + m2 (l1^2 + d2^2) + (m3 + m4)(l1^2 + l2^2)
        p2 = 2 [l1 d2 m2 + l1 l2 (m3 + m4)]
        p3 = I2 + I3 + I4 + m2 d2^2 + (m3 + m4) l2^2
        p4 = m3 + m4
        p5 = I4
        """
        m1, m2, m3, m4 = self.m
        l1, l2 = self.l
        d1, d2 = self.d
        i1, i2, i3, i4 = self.I
        return np.array([
            i1 + i2 + i3 + i4 + m1 * d1**2 + m2 * (l1**2 + d2**2) + (m3 + m4) * (l1**2 + l2**2),
            2.0 * (l1 * d2 * m2 + l1 * l2 * (m3 + m4)),
            i2 + i3 + i4 + m2 * d2**2 + (m3 + m4) * l2**2,
            m3 + m4,
            i4,
        ])

    # ------------------------------------------------------------------ perturbations
    def replace(self, **changes) -> "ScaraParameters":
        """A copy with fields replaced (validated like the original)."""
        return dataclasses.replace(self, **changes)

    def scaled(self, **factors) -> "ScaraParameters":
        """A copy with single entries multiplied, e.g. ``scaled(m2=1.6, b3=0.5)``.

        Keys are a field name followed by the 1-based index (``m1``..``m4``, ``I4``,
        ``b2``, ``l1``, ``d2``) or a bare field name (``g``, or ``m`` to scale all masses).
        """
        fields = {name: list(getattr(self, name)) for name in _FOUR + _TWO}
        g = self.g
        for key, factor in factors.items():
            name = key.rstrip("1234")
            index = key[len(name):]
            if key == "g":
                g *= float(factor)
            elif name not in fields:
                raise ConfigError(f"scaled(): unknown parameter '{key}'")
            elif index:
                i = int(index) - 1
                if not 0 <= i < len(fields[name]):
                    raise ConfigError(f"scaled(): '{key}' has no index {index}")
                fields[name][i] *= float(factor)
            else:
                fields[name] = [v * float(factor) for v in fields[name]]
        return self.replace(g=g, **{k: tuple(v) for k, v in fields.items()})

    def with_m2_change(self, fraction: float) -> "ScaraParameters":
        """The paper's Table II/VII disturbance: the real m2 changed by ``fraction`` (0.6 = +60 %)."""
        return self.scaled(m2=1.0 + fraction)

    def with_payload(self, mass: float, radius: float = 0.0) -> "ScaraParameters":
        """A copy carrying a payload on the tool, centred on the wrist axis.

        The payload is a solid disk of the given radius (0: a point mass), so it adds
        ``mass`` to m4 and ``mass * radius**2 / 2`` to I4.
        """
        if mass < 0 or radius < 0:
            raise ConfigError(f"with_payload(mass={mass}, radius={radius}): both must be >= 0")
        m = list(self.m)
        inertia = list(self.I)
        m[3] += mass
        inertia[3] += 0.5 * mass * radius**2
        return self.replace(m=tuple(m), I=tuple(inertia))
