"""Forward and closed-form inverse kinematics of the SCARA's tool point.

The geometry is read from the plant's joint frames (so from the URDF, the single source),
not typed in again. :func:`scara_drake.robot.plant.scara_joints` guarantees the structure used
here: all joint frames unrotated at q = 0, the elbow and the quill on the arms' x axes,
the wrist on the quill axis, the quill translating along +z and the wrist turning about -z.
Then, for q = (theta1, theta2, theta3, theta4) in the paper's order,

    x   = x_s + l1 cos(theta1) + l2 cos(theta1 + theta2) + [Rz(yaw) t]_x
    y   = y_s + l1 sin(theta1) + l2 sin(theta1 + theta2) + [Rz(yaw) t]_y
    z   = z_0 + theta3
    yaw = theta1 + theta2 - theta4

with (x_s, y_s) the shoulder axis in the world, z_0 the tool point's height at theta3 = 0
and t the tool point in the tool body's frame (``tool_offset``, default its origin, the
flange on the wrist axis). The inverse is the planar two-link solution with two branches,
``elbow="up"`` (theta2 >= 0: seen from above, the elbow lies clockwise of, i.e. to the right
of, the line from the shoulder to the wrist) and ``elbow="down"`` (theta2 < 0, its mirror
image); theta4 is chosen among its 2 pi multiples (the wrist turns +-360 deg) nearest a
given angle, so a yaw slider never makes the wrist unwind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scara_drake.base.errors import ConfigError, UnreachableError
from scara_drake.robot.plant import make_plant, scara_joints

ELBOWS = ("up", "down")



@dataclass(frozen=True)
class ScaraKinematics:
    """Tool-point kinematics of the SCARA (see the module docstring for the equations).

    Attributes:
        shoulder_xy: the shoulder axis in the world's x-y plane [m].
        l1, l2: shoulder-to-elbow and elbow-to-quill distances [m].
        z0: height of the tool point at theta3 = 0 [m].
        tool_offset: the tool point in the tool body's frame [m].
        q_lower, q_upper: joint limits (paper order; rad, rad, m, rad).
    """

    shoulder_xy: tuple
    l1: float
    l2: float
    z0: float
    tool_offset: tuple = (0.0, 0.0, 0.0)
    q_lower: tuple = (-np.inf,) * 4
    q_upper: tuple = (np.inf,) * 4

    @classmethod
    def from_plant(cls, plant, tool_offset=(0.0, 0.0, 0.0)) -> "ScaraKinematics":
        """Read the geometry from a finalized SCARA MultibodyPlant (default context, q = 0)."""
        joints = scara_joints(plant)
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, np.zeros(plant.num_positions()))
        shoulder = joints[0].frame_on_parent().CalcPoseInWorld(context).translation()
        l1 = joints[1].frame_on_parent().GetFixedPoseInBodyFrame().translation()[0]
        l2 = joints[2].frame_on_parent().GetFixedPoseInBodyFrame().translation()[0]
        tool = joints[3].child_body().EvalPoseInWorld(context).translation()
        offset = np.asarray(tool_offset, dtype=float).reshape(3)
        return cls(shoulder_xy=(float(shoulder[0]), float(shoulder[1])), l1=float(l1), l2=float(l2),
                   z0=float(tool[2] + offset[2]), tool_offset=tuple(float(v) for v in offset),
                   q_lower=tuple(float(j.position_lower_limits()[0]) for j in joints),
                   q_upper=tuple(float(j.position_upper_limits()[0]) for j in joints))

    @classmethod
    def from_urdf(cls, urdf=None, tool_offset=(0.0, 0.0, 0.0)) -> "ScaraKinematics":
        """The kinematics of a SCARA URDF (``None``: the packaged one)."""
        return cls.from_plant(make_plant(urdf), tool_offset=tool_offset)

    # ------------------------------------------------------------------ workspace
    @property
    def reach(self) -> tuple[float, float]:
        """(r_min, r_max): distances of the wrist axis from the shoulder axis that theta2's
        limits allow (|l1 - l2| .. l1 + l2 without limits)."""
        l1, l2 = self.l1, self.l2
        lo, hi = self.q_lower[1], self.q_upper[1]
        c_max = 1.0 if lo <= 0.0 <= hi else max(np.cos(lo), np.cos(hi))
        bend = min(max(abs(lo), abs(hi)), np.pi)  # the largest |theta2| allowed
        r = lambda c: float(np.sqrt(max(l1 * l1 + l2 * l2 + 2 * l1 * l2 * c, 0.0)))  # noqa: E731
        return r(np.cos(bend)), r(c_max)

    @property
    def z_range(self) -> tuple[float, float]:
        """Heights of the tool point at the quill's limits [m]."""
        return self.z0 + self.q_lower[2], self.z0 + self.q_upper[2]

    def _offset_xy(self, yaw):
        tx, ty, _ = self.tool_offset
        c, s = np.cos(yaw), np.sin(yaw)
        return tx * c - ty * s, tx * s + ty * c

    # ------------------------------------------------------------------ forward
    def forward(self, q):
        """Tool point and yaw from joint positions q (..., 4): returns ``(p (..., 3), yaw (...))``."""
        q = np.asarray(q, dtype=float)
        t1, t2, t3, t4 = (q[..., i] for i in range(4))
        yaw = t1 + t2 - t4
        ox, oy = self._offset_xy(yaw)
        p = np.stack([self.shoulder_xy[0] + self.l1 * np.cos(t1) + self.l2 * np.cos(t1 + t2) + ox,
                      self.shoulder_xy[1] + self.l1 * np.sin(t1) + self.l2 * np.sin(t1 + t2) + oy,
                      self.z0 + t3], axis=-1)
        return p, yaw

    def within_limits(self, q, tol: float = 1e-12) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= np.array(self.q_lower) - tol) and np.all(q <= np.array(self.q_upper) + tol))

    # ------------------------------------------------------------------ inverse
    def inverse(self, p, yaw: float, elbow: str = "up", q4_near: float = 0.0,
                check_limits: bool = True) -> np.ndarray:
        """Joint positions (paper order) that put the tool point at ``p`` (3) with ``yaw`` [rad].

        ``elbow`` picks the branch (``"up"``: theta2 >= 0, ``"down"``: theta2 <= 0);
        theta4 is the solution nearest ``q4_near``. Raises :class:`UnreachableError`,
        naming the value and the rule, when the point is out of reach or, with
        ``check_limits``, when this branch needs a joint outside its limits.
        """
        if elbow not in ELBOWS:
            raise ConfigError(f"elbow = {elbow!r}: choose one of {', '.join(ELBOWS)}")
        p = np.asarray(p, dtype=float).reshape(3)
        yaw = float(yaw)
        if not (np.all(np.isfinite(p)) and np.isfinite(yaw)):
            raise UnreachableError(f"tool pose p = {p.tolist()}, yaw = {yaw}: must be finite")
        ox, oy = self._offset_xy(yaw)
        dx = p[0] - ox - self.shoulder_xy[0]
        dy = p[1] - oy - self.shoulder_xy[1]
        l1, l2 = self.l1, self.l2
        r2 = dx * dx + dy * dy
        c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        if c2 > 1.0 + 1e-12 or c2 < -1.0 - 1e-12:
            raise UnreachableError(
                f"tool point (x, y) = ({p[0]:.4g}, {p[1]:.4g}) m puts the wrist axis {np.sqrt(r2):.4g} m "
                f"from the shoulder axis; the arms reach {abs(l1 - l2):.4g} .. {l1 + l2:.4g} m")
        s2 = np.sqrt(max(0.0, 1.0 - min(c2, 1.0) ** 2))
        if elbow == "down":
            s2 = -s2
        theta2 = float(np.arctan2(s2, np.clip(c2, -1.0, 1.0)))
        theta1 = float(np.arctan2(dy, dx) - np.arctan2(l2 * s2, l1 + l2 * c2))
        theta1 = float((theta1 + np.pi) % (2 * np.pi) - np.pi)
        theta3 = float(p[2] - self.z0)
        theta4 = theta1 + theta2 - yaw
        k = np.round((q4_near - theta4) / (2 * np.pi))
        if check_limits:  # of the 2 pi multiples inside the limits, the one nearest q4_near
            k_lo = np.ceil((self.q_lower[3] - theta4) / (2 * np.pi) - 1e-12)
            k_hi = np.floor((self.q_upper[3] - theta4) / (2 * np.pi) + 1e-12)
            if k_lo <= k_hi:
                k = np.clip(k, k_lo, k_hi)
        q = np.array([theta1, theta2, theta3, theta4 + 2 * np.pi * k])
        if check_limits:
            lo, hi = np.array(self.q_lower), np.array(self.q_upper)
            names = ("theta1 (shoulder)", "theta2 (elbow)", "theta3 (quill)", "theta4 (wrist)")
            for i in range(4):
                if not lo[i] - 1e-12 <= q[i] <= hi[i] + 1e-12:
                    hint = " (try the other elbow)" if i < 2 else ""
                    unit = "m" if i == 2 else "rad"
                    raise UnreachableError(
                        f"tool pose p = ({p[0]:.4g}, {p[1]:.4g}, {p[2]:.4g}) m, yaw = {yaw:.4g} rad, "
                        f"elbow {elbow}: {names[i]} = {q[i]:.4g} {unit} is outside the joint limits "
                        f"[{lo[i]:.4g}, {hi[i]:.4g}]{hint}")
        return q

    def elbow_of(self, q) -> str:
        """The branch a configuration belongs to: ``"up"`` if theta2 >= 0, else ``"down"``."""
        return "up" if float(np.asarray(q)[1]) >= 0.0 else "down"
