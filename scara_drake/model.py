"""The paper's analytic SCARA model (Rigatos et al. 2023, sections 2-3), corrected.

Every controller and the filter use this one module. All functions are vectorized:
positions/velocities have shape ``(..., 4)``, states ``(..., 8)`` in the paper's order
of eq. (11) (see :mod:`scara_drake.state`), inputs ``(..., 4)``.

Where this code departs from the printed equations the docstring names the entry of
docs/ERRATA.md; the tests in tests/test_errata.py show each printed form disagreeing
with Drake's MultibodyPlant and the corrected form agreeing.
"""

from __future__ import annotations

import numpy as np

from scara_drake.parameters import ScaraParameters
from scara_drake.state import POSITION_INDICES, VELOCITY_INDICES, join, split


def _vec(a, n: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ValueError(f"{name} must have a last dimension of {n}, got shape {a.shape}")
    return a


class ScaraModel:
    """M(theta) theta'' + C(theta, theta') theta' + G(theta) + d~(theta') = tau  (eq. 1).

    Args:
        params: physical parameters; ``None`` reads the packaged URDF.
    """

    def __init__(self, params: ScaraParameters | None = None):
        self.params = params if params is not None else ScaraParameters.from_urdf()
        self._p = self.params.p
        self._b = np.asarray(self.params.b, dtype=float)
        self._g = float(self.params.g)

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
        return np.einsum("...ij,...j->...i", self.mass_matrix(q), _vec(a, 4, "a")) + self.bias(q, v)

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
        q, v = split(_vec(x, 8, "x"))
        return join(v, self.accelerations(q, v, u))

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
        q, v = split(_vec(x, 8, "x"))
        u = _vec(u, 4, "u")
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
