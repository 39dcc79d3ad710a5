"""The paper's analytic SCARA model (Rigatos et al. 2023, sections 2-3), corrected.

Every controller and the filter use this one module. All functions are vectorized:
positions/velocities have shape ``(..., 4)``, states ``(..., 8)`` in the paper's order
of eq. (11) (see :mod:`scara_drake.state`), inputs ``(..., 4)``.

Where this code departs from the printed equations the docstring names the entry of
docs/ERRATA.md; the tests in tests/test_errata.py show each printed form disagreeing
with Drake's MultibodyPlant and the corrected form agreeing.
"""

from __future__ import annotations

import math

import numpy as np

from scara_drake.errors import ConfigError
from scara_drake.parameters import ScaraParameters
from scara_drake.state import POSITION_INDICES, VELOCITY_INDICES, join, split


def _vec(a, n: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ConfigError(f"{name} must have a last dimension of {n}, got shape {a.shape}")
    return a


#: the parameters the dynamics are linear in (eq. 1-3): p1..p5 and the friction b1..b4
THETA_NAMES = ("p1", "p2", "p3", "p4", "p5", "b1", "b2", "b3", "b4")


class ScaraModel:
    """M(theta) theta'' + C(theta, theta') theta' + G(theta) + d~(theta') = tau  (eq. 1).

    The dynamics are linear in the parameter vector ``theta_params`` = (p1..p5, b1..b4) (the
    gravity term is p4 g): ``regressor(q, v, a) @ theta_params`` is the torque. A model at
    other parameters (a filter's estimate) is ``with_theta(...)``; geometry, limits and g
    stay those of ``params``.

    Args:
        params: physical parameters; ``None`` reads the packaged URDF.
        theta: (p1..p5, b1..b4) to use instead of those of ``params``.
    """

    def __init__(self, params: ScaraParameters | None = None, theta=None):
        self.params = params if params is not None else ScaraParameters.from_urdf()
        if theta is None:
            theta = np.concatenate([self.params.p, np.asarray(self.params.b, dtype=float)])
        theta = np.array(theta, dtype=float).reshape(9)
        self.theta_params = theta
        self._p = theta[:5]
        self._b = theta[5:]
        self._g = float(self.params.g)
        self._p_floats = tuple(float(v) for v in self._p)
        self._b_floats = tuple(float(v) for v in self._b)

    def with_theta(self, theta) -> "ScaraModel":
        """The same robot with the parameters (p1..p5, b1..b4) = ``theta``."""
        return ScaraModel(self.params, theta)

    def regressor(self, q, v, a) -> np.ndarray:
        """Y (4 x 9) with Y @ theta_params = M(q) a + C(q, v) + G + d~(v), for one state: the
        dynamics of eq. (1)-(3) written linear in (p1..p5, b1..b4)."""
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        v1, v2, v3, v4 = (float(t) for t in v)
        a1, a2, a3, a4 = (float(t) for t in a)
        Y = np.zeros((4, 9))
        Y[0, 0] = a1
        Y[0, 1] = c2 * a1 + 0.5 * c2 * a2 - s2 * (v1 * v2 + 0.5 * v2 * v2)
        Y[0, 2] = a2
        Y[0, 4] = -a4
        Y[0, 5] = v1
        Y[1, 1] = 0.5 * c2 * a1 + 0.5 * s2 * v1 * v1
        Y[1, 2] = a1 + a2
        Y[1, 4] = -a4
        Y[1, 6] = v2
        Y[2, 3] = a3 + self._g
        Y[2, 7] = v3
        Y[3, 4] = a4 - a1 - a2
        Y[3, 8] = v4
        return Y

    def plausible(self) -> bool:
        """p1..p5 > 0, b >= 0 and M positive definite at every theta2 (checked at cos(theta2)
        = +-1, where the (theta1, theta2, theta4) block is extreme)."""
        p1, p2, p3, p4, p5 = self._p_floats
        if min(p1, p2, p3, p4, p5) <= 0 or min(self._b_floats) < 0:
            return False
        for c2 in (-1.0, 1.0):
            block = np.array([[p1 + p2 * c2, p3 + 0.5 * p2 * c2, -p5], [p3 + 0.5 * p2 * c2, p3, -p5],
                              [-p5, -p5, p5]])
            if np.linalg.eigvalsh(block).min() <= 0:
                return False
        return True

    # ------------------------------------------------------------------ eq. (2)-(4)
    def mass_matrix(self, q) -> np.ndarray:
        """Inertia matrix M(theta) of eq. (2), corrected (ERRATA E2, E3: m21, m22 use p3)."""
        q = _vec(q, 4, "q")
        p1, p2, p3, p4, p5 = self._p
        c2 = np.cos(q[..., 1])
        m = np.zeros(q.shape[:-1] + (4, 4))
        m[..., 0, 0] = p1 + p2 * c2
        m[..., 0, 1] = m[..., 1, 0] = p3 + 0.5 * p2 * c2
        m[..., 1, 1] = p3
        m[..., 2, 2] = p4
        m[..., 0, 3] = m[..., 3, 0] = m[..., 1, 3] = m[..., 3, 1] = -p5
        m[..., 3, 3] = p5
        return m

    def mass_matrix_inverse(self, q) -> np.ndarray:
        """M(theta)^-1 by cofactors over the determinant, eq. (4), corrected (ERRATA E6).

        With m13 = m23 = m34 = 0 the quill decouples (M^-1_33 = 1/p4) and the cofactors
        of eq. (4) reduce to those of the 3x3 block on (theta1, theta2, theta4).
        """
        q = _vec(q, 4, "q")
        p1, p2, p3, p4, p5 = self._p
        c2 = np.cos(q[..., 1])
        a = p1 + p2 * c2       # m11
        b = p3 + 0.5 * p2 * c2  # m12 = m21
        e = p3                  # m22
        c = f = -p5             # m14 = m41, m24 = m42
        k = p5                  # m44
        co11 = e * k - f * f
        co12 = -(b * k - f * c)
        co13 = b * f - e * c
        co22 = a * k - c * c
        co23 = -(a * f - b * c)
        co33 = a * e - b * b
        det = a * co11 + b * co12 + c * co13
        inv = np.zeros(q.shape[:-1] + (4, 4))
        idx = (0, 1, 3)
        cof = ((co11, co12, co13), (co12, co22, co23), (co13, co23, co33))
        for r in range(3):
            for s in range(3):
                inv[..., idx[r], idx[s]] = cof[r][s] / det
        inv[..., 2, 2] = 1.0 / p4
        return inv

    # ------------------------------------------------------------------ eq. (3), (6)-(7)
    def coriolis_matrix(self, q, v) -> np.ndarray:
        """The matrix C~(theta, theta') of eq. (3), corrected (ERRATA E4: c11 = -p2 sin(theta2) theta2')."""
        q = _vec(q, 4, "q")
        v = _vec(v, 4, "v")
        p2 = self._p[1]
        s2 = np.sin(q[..., 1])
        c = np.zeros(np.broadcast_shapes(q.shape, v.shape)[:-1] + (4, 4))
        c[..., 0, 0] = -p2 * s2 * v[..., 1]
        c[..., 0, 1] = -0.5 * p2 * s2 * v[..., 1]
        c[..., 1, 0] = 0.5 * p2 * s2 * v[..., 0]
        return c

    def coriolis(self, q, v) -> np.ndarray:
        """The Coriolis/centrifugal vector C(theta, theta') = C~ theta' of eq. (6) (ERRATA E5)."""
        q = _vec(q, 4, "q")
        v = _vec(v, 4, "v")
        p2 = self._p[1]
        s2 = np.sin(q[..., 1])
        v1, v2 = v[..., 0], v[..., 1]
        out = np.zeros(np.broadcast_shapes(q.shape, v.shape))
        out[..., 0] = -p2 * s2 * (v1 * v2 + 0.5 * v2 * v2)
        out[..., 1] = 0.5 * p2 * s2 * v1 * v1
        return out

    def gravity(self, q) -> np.ndarray:
        """G(theta) = [0, 0, p4 g, 0] of eq. (3)."""
        q = _vec(q, 4, "q")
        out = np.zeros(q.shape)
        out[..., 2] = self._p[3] * self._g
        return out

    def friction(self, v) -> np.ndarray:
        """Viscous friction d~ = [b1 theta1', ..., b4 theta4'] of eq. (3)."""
        return _vec(v, 4, "v") * self._b

    def bias(self, q, v) -> np.ndarray:
        """h = C(theta, theta') + G(theta) + d~(theta'): everything in eq. (8) but M and tau."""
        return self.coriolis(q, v) + self.gravity(q) + self.friction(v)

    # ------------------------------------------------------------------ eq. (8)-(13)
    def accelerations(self, q, v, u) -> np.ndarray:
        """theta'' = M^-1 (tau - C - G - d~), eq. (8)."""
        minv = self.mass_matrix_inverse(q)
        rhs = _vec(u, 4, "u") - self.bias(q, v)
        return np.einsum("...ij,...j->...i", minv, rhs)

    def inverse_dynamics(self, q, v, a) -> np.ndarray:
        """tau = M theta'' + C + G + d~ (eq. 1 solved for the torque)."""
        q, v, a = _vec(q, 4, "q"), _vec(v, 4, "v"), _vec(a, 4, "a")
        if q.ndim == v.ndim == a.ndim == 1:
            return self._inverse_dynamics_one(q, v, a)
        return np.einsum("...ij,...j->...i", self.mass_matrix(q), a) + self.bias(q, v)

    def _inverse_dynamics_one(self, q, v, a):
        """:meth:`inverse_dynamics` for one state in scalar arithmetic (the feedforward)."""
        p1, p2, p3, p4, p5 = self._p_floats
        b1, b2, b3, b4 = self._b_floats
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        v1, v2, v3, v4 = float(v[0]), float(v[1]), float(v[2]), float(v[3])
        a1, a2, a3, a4 = float(a[0]), float(a[1]), float(a[2]), float(a[3])
        m12 = p3 + 0.5 * p2 * c2
        return np.array([
            (p1 + p2 * c2) * a1 + m12 * a2 - p5 * a4 - p2 * s2 * (v1 * v2 + 0.5 * v2 * v2) + b1 * v1,
            m12 * a1 + p3 * a2 - p5 * a4 + 0.5 * p2 * s2 * v1 * v1 + b2 * v2,
            p4 * a3 + p4 * self._g + b3 * v3,
            -p5 * a1 - p5 * a2 + p5 * a4 + b4 * v4,
        ])

    def f(self, x) -> np.ndarray:
        """Drift f(x) of eq. (12)-(13): f_odd = velocities, f_even = -M^-1 (C + G + d~)."""
        q, v = split(_vec(x, 8, "x"))
        drift = -np.einsum("...ij,...j->...i", self.mass_matrix_inverse(q), self.bias(q, v))
        return join(v, drift)

    def g(self, x) -> np.ndarray:
        """Input gain g(x) of eq. (12)-(13), shape (..., 8, 4): rows 2, 4, 6, 8 hold M^-1 (ERRATA E7)."""
        q, _ = split(_vec(x, 8, "x"))
        out = np.zeros(q.shape[:-1] + (8, 4))
        out[..., VELOCITY_INDICES, :] = self.mass_matrix_inverse(q)
        return out

    def xdot(self, x, u) -> np.ndarray:
        """x' = f(x) + g(x) u, eq. (13)."""
        x = _vec(x, 8, "x")
        u = _vec(u, 4, "u")
        if x.ndim == 1 and u.ndim == 1:
            out = np.empty(8)
            out[0::2] = x[1::2]
            out[1::2] = self._accelerations_one(x, u)
            return out
        q, v = split(x)
        return join(v, self.accelerations(q, v, u))

    def _minv_one(self, c2: float):
        """M^-1 entries (i11, i12, i14, i22, i24, i44) of the (theta1, theta2, theta4) block
        at cos(theta2) = c2, by cofactors over the determinant (eq. 4, corrected); the quill's
        entry is 1/p4. Scalar arithmetic for the one-state fast paths."""
        p1, p2, p3, _, p5 = self._p_floats
        a = p1 + p2 * c2    # m11
        b = p3 + 0.5 * p2 * c2  # m12 = m21
        co11 = p3 * p5 - p5 * p5
        co12 = -(b * p5 - p5 * p5)
        co13 = -b * p5 + p3 * p5
        inv_det = 1.0 / (a * co11 + b * co12 - p5 * co13)
        return (co11 * inv_det, co12 * inv_det, co13 * inv_det,
                (a * p5 - p5 * p5) * inv_det, (a * p5 - b * p5) * inv_det, (a * p3 - b * b) * inv_det)

    def _accelerations_one(self, x, u):
        """theta'' = M^-1 (u - h) for one state in scalar arithmetic (the filter's RK4)."""
        _, p2, _, p4, _ = self._p_floats
        b1, b2, b3, b4 = self._b_floats
        v1, v2, v3, v4 = float(x[1]), float(x[3]), float(x[5]), float(x[7])
        s2, c2 = math.sin(x[2]), math.cos(x[2])
        i11, i12, i14, i22, i24, i44 = self._minv_one(c2)
        r1 = float(u[0]) + p2 * s2 * (v1 * v2 + 0.5 * v2 * v2) - b1 * v1
        r2 = float(u[1]) - 0.5 * p2 * s2 * v1 * v1 - b2 * v2
        r3 = float(u[2]) - p4 * self._g - b3 * v3
        r4 = float(u[3]) - b4 * v4
        return (i11 * r1 + i12 * r2 + i14 * r4,
                i12 * r1 + i22 * r2 + i24 * r4,
                r3 / p4,
                i14 * r1 + i24 * r2 + i44 * r4)

    # ------------------------------------------------------------------ eq. (16)-(70)
    def jacobians(self, x, u):
        """A = grad_x f + sum_i grad_x g_i u_i and B = g(x) at (x, u), eq. (16)-(17).

        Derived by hand in closed form. Of all the state variables only theta2 (x3)
        enters M, and only theta2 and the velocities enter C, so with
        theta'' = M^-1 (u - h):

            d theta''/d theta2 = -M^-1 (dM/dtheta2 theta'' + dh/dtheta2)
            d theta''/d theta' = -M^-1 dh/dtheta'

        This is the quotient rule of eq. (21)-(32) on cofactors over det M (eq. 33-49),
        written compactly with d(M^-1) = -M^-1 (dM) M^-1; the corrected element
        derivatives replace the printed ones (ERRATA E8-E12).

        Returns:
            (A, B) of shapes (..., 8, 8) and (..., 8, 4).
        """
        x = _vec(x, 8, "x")
        u = _vec(u, 4, "u")
        if x.ndim == 1 and u.ndim == 1:
            return self._jacobians_one(x, u)
        q, v = split(x)
        p2 = self._p[1]
        s2, c2 = np.sin(q[..., 1]), np.cos(q[..., 1])
        v1, v2 = v[..., 0], v[..., 1]
        minv = self.mass_matrix_inverse(q)
        qdd = np.einsum("...ij,...j->...i", minv, u - self.bias(q, v))
        shape = np.broadcast_shapes(q.shape, u.shape)[:-1]

        # dM/dtheta2 theta'' + dh/dtheta2 (only rows 1, 2 are non-zero)
        w = np.zeros(shape + (4,))
        w[..., 0] = -p2 * s2 * (qdd[..., 0] + 0.5 * qdd[..., 1]) - p2 * c2 * (v1 * v2 + 0.5 * v2 * v2)
        w[..., 1] = -0.5 * p2 * s2 * qdd[..., 0] + 0.5 * p2 * c2 * v1 * v1
        # dh/dtheta'
        dh_dv = np.zeros(shape + (4, 4))
        dh_dv[..., 0, 0] = -p2 * s2 * v2
        dh_dv[..., 0, 1] = -p2 * s2 * (v1 + v2)
        dh_dv[..., 1, 0] = p2 * s2 * v1
        dh_dv[..., [0, 1, 2, 3], [0, 1, 2, 3]] += self._b

        a = np.zeros(shape + (8, 8))
        a[..., POSITION_INDICES, VELOCITY_INDICES] = 1.0
        a[..., VELOCITY_INDICES, 2] = -np.einsum("...ij,...j->...i", minv, w)
        a[..., VELOCITY_INDICES[:, None], VELOCITY_INDICES[None, :]] = -minv @ dh_dv
        b = np.zeros(shape + (8, 4))
        b[..., VELOCITY_INDICES, :] = minv
        return a, b

    def _jacobians_one(self, x, u):
        """:meth:`jacobians` for one state, in scalar arithmetic: the same closed form,
        without the per-call overhead of small numpy arrays (the controller's hot path;
        tests/test_model.py checks it against the vectorized path)."""
        _, p2, _, p4, _ = self._p_floats
        b1, b2, b3, b4 = self._b_floats
        # the quill's rows are constant (theta3'' = (u3 - p4 g - b3 v3) / p4): no v3, u3 needed
        v1, v2, v4 = float(x[1]), float(x[3]), float(x[7])
        u1, u2, u4 = float(u[0]), float(u[1]), float(u[3])
        s2, c2 = math.sin(x[2]), math.cos(x[2])
        # M^-1 by cofactors of the (theta1, theta2, theta4) block, eq. (4); quill: 1/p4
        i11, i12, i14, i22, i24, i44 = self._minv_one(c2)
        i33 = 1.0 / p4
        # theta'' = M^-1 (u - h)
        cv = v1 * v2 + 0.5 * v2 * v2
        r1 = u1 + p2 * s2 * cv - b1 * v1
        r2 = u2 - 0.5 * p2 * s2 * v1 * v1 - b2 * v2
        r4 = u4 - b4 * v4
        a1 = i11 * r1 + i12 * r2 + i14 * r4
        a2 = i12 * r1 + i22 * r2 + i24 * r4
        # w = dM/dtheta2 theta'' + dh/dtheta2
        w1 = -p2 * s2 * (a1 + 0.5 * a2) - p2 * c2 * cv
        w2 = -0.5 * p2 * s2 * a1 + 0.5 * p2 * c2 * v1 * v1
        # dh/dtheta' (rows 1, 2 of the Coriolis part plus the friction diagonal)
        h11, h12 = -p2 * s2 * v2 + b1, -p2 * s2 * (v1 + v2)
        h21, h22 = p2 * s2 * v1, b2
        A = np.zeros((8, 8))
        A[0, 1] = A[2, 3] = A[4, 5] = A[6, 7] = 1.0
        for row, (mi1, mi2, mi4) in ((1, (i11, i12, i14)), (3, (i12, i22, i24)), (7, (i14, i24, i44))):
            A[row, 2] = -(mi1 * w1 + mi2 * w2)
            A[row, 1] = -(mi1 * h11 + mi2 * h21)
            A[row, 3] = -(mi1 * h12 + mi2 * h22)
            A[row, 7] = -mi4 * b4
        A[5, 5] = -i33 * b3
        B = np.zeros((8, 4))
        B[1, 0], B[1, 1], B[1, 3] = i11, i12, i14
        B[3, 0], B[3, 1], B[3, 3] = i12, i22, i24
        B[5, 2] = i33
        B[7, 0], B[7, 1], B[7, 3] = i14, i24, i44
        return A, B
