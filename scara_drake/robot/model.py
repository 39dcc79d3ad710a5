"""The paper's analytic SCARA model (Rigatos et al. 2023, sections 2-3), corrected.

:class:`ScaraModel` is the model's Python face: every controller, the filter, the tuning and
the planners take one. Its arithmetic is :mod:`scara_drake.kernels.dynamics` (the package's one
implementation, compiled: :mod:`scara_drake.kernels.compiled`), evaluated for any number of states
at once: positions/velocities have shape ``(..., 4)``, states ``(..., 8)`` in the paper's
order of eq. (11) (see :mod:`scara_drake.base.state`), inputs ``(..., 4)``.

Where the model departs from the printed equations the docstrings name the entry of
docs/ERRATA.md; the tests in tests/test_errata.py show each printed form disagreeing with
Drake's MultibodyPlant and the corrected form agreeing.
"""

from __future__ import annotations

import numpy as np

from scara_drake.base.errors import ConfigError
from scara_drake.base.state import VELOCITY_INDICES, join, split
from scara_drake.kernels.compiled import kernels
from scara_drake.robot.parameters import ScaraParameters


def _vec(a, n: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ConfigError(f"{name} must have a last dimension of {n}, got shape {a.shape}")
    return a


def _rows(*arrays):
    """The arrays broadcast against each other's leading shape, as C-contiguous (N, k) rows,
    and that leading shape."""
    lead = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    rows = [np.ascontiguousarray(np.broadcast_to(a, lead + a.shape[-1:]).reshape(-1, a.shape[-1])) for a in arrays]
    return rows, lead


def _batched(kernel, shape: tuple, inputs, *params) -> np.ndarray:
    """``kernel(*rows, *params, out)`` (a ``kernels().*_many``) on the inputs broadcast to rows
    (:func:`_rows`), its output of ``shape`` per row, shaped back to the inputs' leading shape."""
    rows, lead = _rows(*inputs)
    out = np.empty((rows[0].shape[0],) + shape)
    kernel(*rows, *params, out)
    return out.reshape(lead + shape)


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
        self.theta_params = np.array(theta, dtype=float).reshape(9)
        self._g = float(self.params.g)

    def with_theta(self, theta) -> "ScaraModel":
        """The same robot with the parameters (p1..p5, b1..b4) = ``theta``."""
        return ScaraModel(self.params, theta)

    def regressor(self, q, v, a) -> np.ndarray:
        """Y (..., 4, 9) with Y @ theta_params = M(q) a + C(q, v) + G + d~(v): the dynamics of
        eq. (1)-(3) written linear in (p1..p5, b1..b4)."""
        return _batched(kernels().regressor_many, (4, 9), (_vec(q, 4, "q"), _vec(v, 4, "v"), _vec(a, 4, "a")),
                        self._g)

    def plausible(self) -> bool:
        """p1..p5 > 0, b >= 0 and M positive definite at every theta2 (checked at cos(theta2)
        = +-1, where the (theta1, theta2, theta4) block is extreme)."""
        out = np.empty(1)
        kernels().plausible_many(self.theta_params.reshape(1, 9), out)
        return bool(out[0])

    # ------------------------------------------------------------------ eq. (2)-(4)
    def mass_matrix(self, q) -> np.ndarray:
        """Inertia matrix M(theta) of eq. (2), corrected (ERRATA E2, E3: m21, m22 use p3)."""
        return _batched(kernels().mass_matrix_many, (4, 4), (_vec(q, 4, "q"),), self.theta_params)

    def mass_matrix_inverse(self, q) -> np.ndarray:
        """M(theta)^-1 by cofactors over the determinant, eq. (4), corrected (ERRATA E6): with
        m13 = m23 = m34 = 0 the quill decouples (M^-1_33 = 1/p4) and the cofactors of eq. (4)
        reduce to those of the 3x3 block on (theta1, theta2, theta4)."""
        return _batched(kernels().mass_matrix_inverse_many, (4, 4), (_vec(q, 4, "q"),), self.theta_params)

    # ------------------------------------------------------------------ eq. (3), (6)-(7)
    def bias(self, q, v) -> np.ndarray:
        """h = C(theta, theta') + G(theta) + d~(theta'): everything in eq. (8) but M and tau."""
        return _batched(kernels().bias_many, (4,), (_vec(q, 4, "q"), _vec(v, 4, "v")), self.theta_params, self._g)

    def gravity(self, q) -> np.ndarray:
        """G(theta) = [0, 0, p4 g, 0] of eq. (3): the bias at rest."""
        q = _vec(q, 4, "q")
        return self.bias(q, np.zeros_like(q))

    def friction(self, v) -> np.ndarray:
        """Viscous friction d~ = [b1 theta1', ..., b4 theta4'] of eq. (3)."""
        return _vec(v, 4, "v") * self.theta_params[5:]

    def coriolis(self, q, v) -> np.ndarray:
        """The Coriolis/centrifugal vector C(theta, theta') = C~ theta' of eq. (6) (ERRATA E5):
        the bias less gravity and friction."""
        q, v = _vec(q, 4, "q"), _vec(v, 4, "v")
        return self.bias(q, v) - self.gravity(q) - self.friction(v)

    # ------------------------------------------------------------------ eq. (8)-(13)
    def accelerations(self, q, v, u) -> np.ndarray:
        """theta'' = M^-1 (tau - C - G - d~), eq. (8)."""
        q, v = _vec(q, 4, "q"), _vec(v, 4, "v")
        return split(self.xdot(join(*np.broadcast_arrays(q, v)), u))[1]

    def inverse_dynamics(self, q, v, a) -> np.ndarray:
        """tau = M theta'' + C + G + d~ (eq. 1 solved for the torque)."""
        return _batched(kernels().inverse_dynamics_many, (4,), (_vec(q, 4, "q"), _vec(v, 4, "v"), _vec(a, 4, "a")),
                        self.theta_params, self._g)

    def xdot(self, x, u) -> np.ndarray:
        """x' = f(x) + g(x) u, eq. (13)."""
        return _batched(kernels().xdot_many, (8,), (_vec(x, 8, "x"), _vec(u, 4, "u")), self.theta_params, self._g)

    def f(self, x) -> np.ndarray:
        """Drift f(x) of eq. (12)-(13): f_odd = velocities, f_even = -M^-1 (C + G + d~)."""
        x = _vec(x, 8, "x")
        return self.xdot(x, np.zeros(x.shape[:-1] + (4,)))

    def g(self, x) -> np.ndarray:
        """Input gain g(x) of eq. (12)-(13), shape (..., 8, 4): rows 2, 4, 6, 8 hold M^-1 (ERRATA E7)."""
        q, _ = split(_vec(x, 8, "x"))
        out = np.zeros(q.shape[:-1] + (8, 4))
        out[..., VELOCITY_INDICES, :] = self.mass_matrix_inverse(q)
        return out

    # ------------------------------------------------------------------ eq. (16)-(70)
    def jacobians(self, x, u):
        """A = grad_x f + sum_i grad_x g_i u_i and B = g(x) at (x, u), eq. (16)-(17)
        (:func:`scara_drake.kernels.dynamics.jacobians`: the quotient rule of eq. (21)-(32) on cofactors
        over det M, eq. (33)-(49), with the corrected element derivatives, ERRATA E8-E12).

        Returns:
            (A, B) of shapes (..., 8, 8) and (..., 8, 4).
        """
        (x, u), lead = _rows(_vec(x, 8, "x"), _vec(u, 4, "u"))
        A, B = np.empty((x.shape[0], 8, 8)), np.empty((x.shape[0], 8, 4))
        kernels().jacobians_many(x, u, self.theta_params, self._g, A, B)
        return A.reshape(lead + (8, 8)), B.reshape(lead + (8, 4))

    def coriolis_matrix(self, q, v) -> np.ndarray:
        """The matrix C~(theta, theta') of eq. (3), corrected (ERRATA E4: c11 = -p2 sin(theta2)
        theta2'), with C~ theta' = :meth:`coriolis`; the only one of C~'s several
        factorizations the paper prints."""
        q, v = _vec(q, 4, "q"), _vec(v, 4, "v")
        p2 = self.theta_params[1]
        s2 = np.sin(q[..., 1])
        c = np.zeros(np.broadcast_shapes(q.shape, v.shape)[:-1] + (4, 4))
        c[..., 0, 0] = -p2 * s2 * v[..., 1]
        c[..., 0, 1] = -0.5 * p2 * s2 * v[..., 1]
        c[..., 1, 0] = 0.5 * p2 * s2 * v[..., 0]
        return c
