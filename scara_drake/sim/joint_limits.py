"""Joint limits for a continuous-time plant, from Drake's C++ primitives.

Drake's continuous MultibodyPlant ignores joint position limits (a discrete plant enforces
them, but is first order and ~1e-2 rad off here: docs/DEVELOPERS.md). :class:`JointLimitForces`
adds a stiff one-sided spring-damper on every joint beyond its URDF limit, applied through the
plant's ``applied_generalized_force`` port. It sits on the continuous path (every integrator
stage evaluates it), so it is a Diagram of C++ primitives (AffineSystem, Saturation,
MatrixGain): no Python runs while the plant is integrated.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import AffineSystem, MatrixGain, Saturation

#: slope of the damper's onset [1/s]: the damping reaches c v once the penetration is |v| / K
#: (1 um at 1 m/s), so a joint entering its stop is not pulled back by it
DAMPING_ONSET = 1e6


def joint_limit_gains(model, omega: float = 150.0):
    """(k, c): stiffness m omega^2 and critical damping 2 m omega per joint, m the diagonal of
    M(q) at mid-range."""
    m = np.diag(model.mass_matrix(model.params.q_mid))
    return m * omega**2, 2.0 * m * omega


class JointLimitForces(Diagram):
    """tau_i = -k_i (q_i - q_limit) - c_i v_i while q_i is beyond its limit and moving further
    out (no damping while it returns), else 0.

    k_i = m_i omega^2 and c_i = 2 m_i omega (critically damped) with m_i the diagonal of M(q)
    at mid-range and omega = 150 rad/s: stiff enough that the 300 N quill actuator pushes at
    most 300 / k3 ~ 5 mm past its stop, soft enough for RK3 at the default 1 ms steps
    (omega h = 0.15; the error control shortens them where it must). Input ``plant_state``
    (8, Drake order); output ``generalized_force`` (4).

    Built from piecewise-linear C++ primitives, with relu = Saturation(0, inf) and
    min(a, b) = a - relu(a - b):

        r1   = relu([q - q_upper, q_lower - q, v, -v]) = [pen+, pen-, v+, v-]
        r2   = relu([r1, v+ - K pen+, v- - K pen-])     (r1 >= 0 passes unchanged; K = DAMPING_ONSET)
        d_up = min(v+, K pen+) = v+ - r2[16:20],  d_lo = min(v-, K pen-) = v- - r2[20:24]
        tau  = -k (pen+ - pen-) - c (d_up - d_lo)

    Five systems in a chain (Affine, Saturation, MatrixGain, Saturation, MatrixGain): each
    integrator stage evaluates all of them, so r1 rides through the second relu instead of
    a Multiplexer beside it.

    d_up is v while the joint is above its upper limit and moving up (0 otherwise), except
    in the first |v| / K of penetration, where it ramps in. The time spent at the limits is
    counted from the logged state (``simulate``), not here.
    """

    def __init__(self, model, omega: float = 150.0):
        super().__init__()
        p = model.params
        lower, upper = np.array(p.q_lower, dtype=float), np.array(p.q_upper, dtype=float)
        k, c = joint_limit_gains(model, omega)
        self.lower, self.upper, self.k, self.c = lower, upper, k, c
        eye, K = np.eye(4), DAMPING_ONSET
        builder = DiagramBuilder()
        # z1 = [q - q_upper, q_lower - q, v, -v] -> r1 = relu(z1) = [pen+, pen-, v+, v-]
        D1 = np.zeros((16, 8))
        D1[0:4, 0:4], D1[4:8, 0:4], D1[8:12, 4:8], D1[12:16, 4:8] = eye, -eye, eye, -eye
        offset = np.concatenate([-upper, lower, np.zeros(8)])
        shift = builder.AddNamedSystem("offsets", AffineSystem(
            np.zeros((0, 0)), np.zeros((0, 8)), np.zeros(0), np.zeros((16, 0)), D1, offset))
        relu1 = builder.AddNamedSystem("relu_penetration_velocity", Saturation(np.zeros(16), np.full(16, np.inf)))
        # z2 = [r1, v+ - K pen+, v- - K pen-] -> r2 = relu(z2); min(v+, K pen+) = v+ - r2[16:20]
        D2 = np.zeros((24, 16))
        D2[0:16, 0:16] = np.eye(16)
        D2[16:20, 8:12], D2[16:20, 0:4], D2[20:24, 12:16], D2[20:24, 4:8] = eye, -K * eye, eye, -K * eye
        onset = builder.AddNamedSystem("damper_onset", MatrixGain(D2))
        relu2 = builder.AddNamedSystem("relu_onset", Saturation(np.zeros(24), np.full(24, np.inf)))
        # tau = -k (pen+ - pen-) - c [(v+ - r2[16:20]) - (v- - r2[20:24])]
        T = np.zeros((4, 24))
        T[:, 0:4], T[:, 4:8] = -np.diag(k), np.diag(k)
        T[:, 8:12], T[:, 16:20], T[:, 12:16], T[:, 20:24] = -np.diag(c), np.diag(c), np.diag(c), -np.diag(c)
        force = builder.AddNamedSystem("spring_damper", MatrixGain(T))
        builder.Connect(shift.get_output_port(), relu1.get_input_port())
        builder.Connect(relu1.get_output_port(), onset.get_input_port())
        builder.Connect(onset.get_output_port(), relu2.get_input_port())
        builder.Connect(relu2.get_output_port(), force.get_input_port())
        builder.ExportInput(shift.get_input_port(), "plant_state")
        builder.ExportOutput(force.get_output_port(), "generalized_force")
        builder.BuildInto(self)
        self.set_name("joint_limits")

    def force(self, q, v):
        """The same law in numpy (for tests and analysis): tau for positions q, velocities v."""
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        pen_up, pen_lo = np.maximum(q - self.upper, 0.0), np.maximum(self.lower - q, 0.0)
        d_up = np.minimum(np.maximum(v, 0.0), DAMPING_ONSET * pen_up)
        d_lo = np.minimum(np.maximum(-v, 0.0), DAMPING_ONSET * pen_lo)
        return -self.k * (pen_up - pen_lo) - self.c * (d_up - d_lo)


def limit_counts(q, lower, upper) -> dict:
    """Per joint, the samples at which it was beyond its limits, from sampled positions (N, 4)
    (the counters ``jointN_at_limit_updates`` of metrics.json)."""
    q = np.asarray(q, dtype=float)
    beyond = (q < np.asarray(lower)) | (q > np.asarray(upper))
    return {f"joint{j + 1}_at_limit_updates": int(n) for j, n in enumerate(beyond.sum(axis=0))}
