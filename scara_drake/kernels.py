"""Compiled (numba) kernels for the per-sample arithmetic of the filter and the controller.

Everything here is ``@njit(cache=True)`` on float64 arrays and scalars: no Python objects
in the hot path, no allocation beyond small work arrays. Each kernel equals a numpy/scipy
path of the project (tests/test_kernels.py checks it to <= 1e-12 relative);
benchmarks/kernels.py times both in the same run.

Parameters are explicit, so that a filter can estimate them:

    theta = (p1, p2, p3, p4, p5, b1, b2, b3, b4)      (:func:`theta_from_params`)

with p1..p5 of eq. (2)-(3) (``ScaraParameters.p``) and the viscous friction b1..b4
(``ScaraParameters.b``); the gravity g is a separate scalar. States are in the paper's
order x = [q1, v1, q2, v2, q3, v3, q4, v4] (:mod:`scara_drake.state`).

Model (equal to :class:`scara_drake.model.ScaraModel` built from the same parameters):

* ``accelerations(x, u, theta, g)`` (4,), ``xdot(x, u, theta, g)`` (8,),
  ``jacobians(x, u, theta, g)`` -> (A (8, 8), B (8, 4)); the ``*_d`` variants take a
  generalized disturbance force d (4,): q'' = M^-1 (u + d - h); d q''/d d = M^-1 = B rows.
* ``inverse_dynamics(q, v, a, theta, g)`` (4,), ``mass_matrix(q, theta)``,
  ``mass_matrix_inverse(q, theta)`` (4, 4).
* ``regressor(q, v, a, g)`` Y (4, 9): Y @ theta = M(q) a + C(q, v) + G + d~(v).
* ``accelerations_theta_jacobian(x, u, theta, g)`` (4, 9): d q''/d theta = -M^-1 Y(q, v, q'');
  ``_d`` variant with d.
* ``rk4_step(x, u, theta, g, h)`` (8,) (= hinf_kalman_filter.rk4_step), ``rk4_step_d``.

Augmented filter state z = [x (8), d (4) if nd, theta (9) if npar] (random walks for the
appended states): ``augmented_xdot``, ``augmented_rk4_step``, ``augmented_jacobians``
(A (n, n) with the d and theta columns, B (n, 4)).

Kalman filter, generic n (the measured channels are x1, x3, x5, x7):
``discretize``, ``kf_covariance_update``, ``kf_time_update`` (n = 8),
``kf_time_update_augmented``, ``kf_screen``, ``kf_measurement_update``, ``kf_step`` (the
whole of HinfKalmanFilter._estimate).

Riccati (A^T P + P A + Q - P S P = 0, S symmetric, possibly indefinite), any n (used with
8, and 12 = 8 error states + 4 integral states): ``hinf_quadratic_term``, ``hinf_gain``,
``riccati_blocks`` (the decoupled components: the quill with the default weights),
``lyapunov_schur`` (Bartels-Stewart on a real Schur form computed in numba: Householder
Hessenberg reduction + LAPACK dlahqr's double-shift QR, ported), ``lyapunov_kron`` (the
n(n+1)/2 symmetric Kronecker system by LU), ``riccati_residual``, ``newton_kleinman``
(per component; method LYAP_AUTO: Kronecker up to KRON_MAX states, Schur above),
``riccati_certified``, ``riccati_warm`` (the warm-started path of HinfRiccatiSolver.solve);
``riccati_solve`` is a Python drop-in for HinfRiccatiSolver.solve around it (the scipy
fallback and the eigenvalue validation stay in Python). ``lyapunov_lapack`` (scipy's LAPACK
dgees + dtrsyl called from numba) is for comparison only.

Controller: ``feedforward`` (the midpoint feedforward), ``controller_linearize_solve``
and ``controller_output`` (NonlinearHinfController._update for all states tracked and all
inputs actuated, split where the scipy fallback may have to run).

Hot path (one call per system and sample; numba's dispatch costs ~50 ns per array
argument and ~350 ns per returned array, so the constants are packed in one vector and
the results written into one preallocated buffer): ``kf_config`` / ``kf_out`` /
``kf_step_into``; ``controller_config`` / ``controller_out`` / ``controller_step_into`` /
``controller_output_into``, and ``ControllerStep`` around them with the Python fallback.
``warm_up()`` compiles or loads them (call it once before starting worker processes).

Importing this module only defines the kernels (numba compiles, or loads from the on-disk
cache, each one on its first call); import it lazily where numba's import time matters.
Numba's cache is per source file and does not notice a change in another file, so every
kernel and everything it calls lives in this one file.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

_JIT = dict(cache=True, nogil=True, error_model="numpy")

#: indices of the measured positions (and of the positions in the state)
POSITIONS = np.array([0, 2, 4, 6])
N_THETA = 9
N_DIST = 4

# ---------------------------------------------------------------------------- LAPACK
# Only lyapunov_lapack (the reference implementation inside numba, for the benchmark) calls
# LAPACK. Its symbols are registered with LLVM on the first call of that wrapper: compiling
# or loading from the cache a kernel that references an unregistered symbol is a fatal LLVM
# error, so no other kernel may call _lyapunov_lapack_into.
_LAPACK = {"dgees": 15, "dtrsyl": 13}
_PREFIX = "scara_drake_kernels_"
_lapack_registered = False


def _register_lapack():
    """Make scipy's LAPACK dgees/dtrsyl (scipy.linalg.cython_lapack) known to LLVM by name."""
    global _lapack_registered
    if not _lapack_registered:
        import llvmlite.binding as llvm
        from numba.extending import get_cython_function_address

        for name in _LAPACK:
            llvm.add_symbol(_PREFIX + name, get_cython_function_address("scipy.linalg.cython_lapack", name))
        _lapack_registered = True


_vp = types.voidptr
_dgees = types.ExternalFunction(_PREFIX + "dgees", types.void(*([_vp] * _LAPACK["dgees"])))
_dtrsyl = types.ExternalFunction(_PREFIX + "dtrsyl", types.void(*([_vp] * _LAPACK["dtrsyl"])))


def theta_from_params(params) -> np.ndarray:
    """theta = (p1..p5, b1..b4) of a :class:`~scara_drake.parameters.ScaraParameters`
    (its gravity is ``params.g``)."""
    return np.concatenate([np.asarray(params.p, float), np.asarray(params.b, float)])


_ZERO4 = np.zeros(4)


# ============================================================================ model
@njit(**_JIT)
def _minv(c2, th):
    """M^-1 entries (i11, i12, i14, i22, i24, i44) of the (q1, q2, q4) block at cos q2 = c2
    (ScaraModel._minv_one, same operations); the quill's entry is 1/p4."""
    p1, p2, p3, p5 = th[0], th[1], th[2], th[4]
    a = p1 + p2 * c2
    b = p3 + 0.5 * p2 * c2
    co11 = p3 * p5 - p5 * p5
    co12 = -(b * p5 - p5 * p5)
    co13 = -b * p5 + p3 * p5
    inv_det = 1.0 / (a * co11 + b * co12 - p5 * co13)
    return (co11 * inv_det, co12 * inv_det, co13 * inv_det,
            (a * p5 - p5 * p5) * inv_det, (a * p5 - b * p5) * inv_det, (a * p3 - b * b) * inv_det)


@njit(**_JIT)
def _qdd(x, u, d, th, g):
    """q'' = M^-1 (u + d - h) as four floats (ScaraModel._accelerations_one plus d)."""
    p2, p4 = th[1], th[3]
    b1, b2, b3, b4 = th[5], th[6], th[7], th[8]
    v1, v2, v3, v4 = x[1], x[3], x[5], x[7]
    s2, c2 = math.sin(x[2]), math.cos(x[2])
    i11, i12, i14, i22, i24, i44 = _minv(c2, th)
    r1 = (u[0] + d[0]) + p2 * s2 * (v1 * v2 + 0.5 * v2 * v2) - b1 * v1
    r2 = (u[1] + d[1]) - 0.5 * p2 * s2 * v1 * v1 - b2 * v2
    r3 = (u[2] + d[2]) - p4 * g - b3 * v3
    r4 = (u[3] + d[3]) - b4 * v4
    return (i11 * r1 + i12 * r2 + i14 * r4,
            i12 * r1 + i22 * r2 + i24 * r4,
            r3 / p4,
            i14 * r1 + i24 * r2 + i44 * r4)


@njit(**_JIT)
def accelerations_d(x, u, d, theta, g):
    """q'' (4,) = M^-1 (u + d - C - G - d~) at the state x (8,)."""
    a1, a2, a3, a4 = _qdd(x, u, d, theta, g)
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = a1, a2, a3, a4
    return out


@njit(**_JIT)
def accelerations(x, u, theta, g):
    """q'' (4,) = M^-1 (u - C - G - d~) (ScaraModel.accelerations / _accelerations_one)."""
    return accelerations_d(x, u, _ZERO4, theta, g)


@njit(**_JIT)
def _xdot_into(x, u, d, th, g, out):
    a1, a2, a3, a4 = _qdd(x, u, d, th, g)
    out[0], out[2], out[4], out[6] = x[1], x[3], x[5], x[7]
    out[1], out[3], out[5], out[7] = a1, a2, a3, a4


@njit(**_JIT)
def xdot_d(x, u, d, theta, g):
    """x' (8,) with the disturbance force d (4,)."""
    out = np.empty(8)
    _xdot_into(x, u, d, theta, g, out)
    return out


@njit(**_JIT)
def xdot(x, u, theta, g):
    """x' (8,) = f(x) + g(x) u, eq. (13) (ScaraModel.xdot)."""
    return xdot_d(x, u, _ZERO4, theta, g)


@njit(**_JIT)
def mass_matrix(q, theta):
    """M(q) (4, 4), eq. (2) corrected (ScaraModel.mass_matrix)."""
    p1, p2, p3, p4, p5 = theta[0], theta[1], theta[2], theta[3], theta[4]
    c2 = math.cos(q[1])
    m = np.zeros((4, 4))
    m[0, 0] = p1 + p2 * c2
    m[0, 1] = m[1, 0] = p3 + 0.5 * p2 * c2
    m[1, 1] = p3
    m[2, 2] = p4
    m[0, 3] = m[3, 0] = m[1, 3] = m[3, 1] = -p5
    m[3, 3] = p5
    return m


@njit(**_JIT)
def mass_matrix_inverse(q, theta):
    """M(q)^-1 (4, 4) by cofactors (ScaraModel.mass_matrix_inverse)."""
    i11, i12, i14, i22, i24, i44 = _minv(math.cos(q[1]), theta)
    m = np.zeros((4, 4))
    m[0, 0], m[0, 1], m[0, 3] = i11, i12, i14
    m[1, 0], m[1, 1], m[1, 3] = i12, i22, i24
    m[3, 0], m[3, 1], m[3, 3] = i14, i24, i44
    m[2, 2] = 1.0 / theta[3]
    return m


@njit(**_JIT)
def _inverse_dynamics4(q1, v, a, th, g):
    """tau as four floats (ScaraModel._inverse_dynamics_one, same operations); q1 = q2 angle."""
    p1, p2, p3, p4, p5 = th[0], th[1], th[2], th[3], th[4]
    b1, b2, b3, b4 = th[5], th[6], th[7], th[8]
    s2, c2 = math.sin(q1), math.cos(q1)
    v1, v2, v3, v4 = v[0], v[1], v[2], v[3]
    a1, a2, a3, a4 = a[0], a[1], a[2], a[3]
    m12 = p3 + 0.5 * p2 * c2
    return ((p1 + p2 * c2) * a1 + m12 * a2 - p5 * a4 - p2 * s2 * (v1 * v2 + 0.5 * v2 * v2) + b1 * v1,
            m12 * a1 + p3 * a2 - p5 * a4 + 0.5 * p2 * s2 * v1 * v1 + b2 * v2,
            p4 * a3 + p4 * g + b3 * v3,
            -p5 * a1 - p5 * a2 + p5 * a4 + b4 * v4)


@njit(**_JIT)
def inverse_dynamics(q, v, a, theta, g):
    """tau (4,) = M(q) a + C(q, v) + G + d~(v) (ScaraModel.inverse_dynamics)."""
    t1, t2, t3, t4 = _inverse_dynamics4(q[1], v, a, theta, g)
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = t1, t2, t3, t4
    return out


@njit(**_JIT)
def _regressor_into(q1, v, a, g, Y):
    """Y (4, 9) with Y theta = M a + C + G + d~ (q1: the elbow angle q2)."""
    s2, c2 = math.sin(q1), math.cos(q1)
    v1, v2 = v[0], v[1]
    a1, a2, a3, a4 = a[0], a[1], a[2], a[3]
    Y[:, :] = 0.0
    # row 1: (p1 + p2 c2) a1 + (p3 + p2 c2 / 2) a2 - p5 a4 - p2 s2 (v1 v2 + v2^2 / 2) + b1 v1
    Y[0, 0] = a1
    Y[0, 1] = c2 * a1 + 0.5 * c2 * a2 - s2 * (v1 * v2 + 0.5 * v2 * v2)
    Y[0, 2] = a2
    Y[0, 4] = -a4
    Y[0, 5] = v1
    # row 2: (p3 + p2 c2 / 2) a1 + p3 a2 - p5 a4 + p2 s2 v1^2 / 2 + b2 v2
    Y[1, 1] = 0.5 * c2 * a1 + 0.5 * s2 * v1 * v1
    Y[1, 2] = a1 + a2
    Y[1, 4] = -a4
    Y[1, 6] = v2
    # row 3: p4 (a3 + g) + b3 v3
    Y[2, 3] = a3 + g
    Y[2, 7] = v[2]
    # row 4: p5 (a4 - a1 - a2) + b4 v4
    Y[3, 4] = a4 - a1 - a2
    Y[3, 8] = v[3]


@njit(**_JIT)
def regressor(q, v, a, g):
    """Y(q, v, a, g) (4, 9): Y @ theta = M(q) a + C(q, v) + G + d~(v) (linear in theta)."""
    Y = np.empty((4, N_THETA))
    _regressor_into(q[1], v, a, g, Y)
    return Y


@njit(**_JIT)
def _dqdd_dtheta_into(x, u, d, th, g, out, Y, v, a):
    """out (4, 9) = d q''/d theta = -M^-1 Y(q, v, q''); Y (4, 9), v (4), a (4) are work."""
    a1, a2, a3, a4 = _qdd(x, u, d, th, g)
    v[0], v[1], v[2], v[3] = x[1], x[3], x[5], x[7]
    a[0], a[1], a[2], a[3] = a1, a2, a3, a4
    _regressor_into(x[2], v, a, g, Y)
    i11, i12, i14, i22, i24, i44 = _minv(math.cos(x[2]), th)
    i33 = 1.0 / th[3]
    for k in range(N_THETA):
        y1, y2, y3, y4 = Y[0, k], Y[1, k], Y[2, k], Y[3, k]
        out[0, k] = -(i11 * y1 + i12 * y2 + i14 * y4)
        out[1, k] = -(i12 * y1 + i22 * y2 + i24 * y4)
        out[2, k] = -(i33 * y3)
        out[3, k] = -(i14 * y1 + i24 * y2 + i44 * y4)


@njit(**_JIT)
def accelerations_theta_jacobian_d(x, u, d, theta, g):
    """d q''/d theta (4, 9) = -M^-1 Y(q, v, q'') with q'' = M^-1 (u + d - h)."""
    out = np.empty((4, N_THETA))
    _dqdd_dtheta_into(x, u, d, theta, g, out, np.empty((4, N_THETA)), np.empty(4), np.empty(4))
    return out


@njit(**_JIT)
def accelerations_theta_jacobian(x, u, theta, g):
    """d q''/d theta (4, 9) = -M^-1 Y(q, v, q'') (differentiating M q'' + h = u at fixed u)."""
    return accelerations_theta_jacobian_d(x, u, _ZERO4, theta, g)


@njit(**_JIT)
def _jacobians_into(x, u, d, th, g, A, B):
    """Write the non-zeros of A (8, 8) and B (8, 4) into the top-left of zeroed A, B
    (ScaraModel._jacobians_one, same operations, with u + d in place of u)."""
    p2, p4 = th[1], th[3]
    b1, b2, b3, b4 = th[5], th[6], th[7], th[8]
    v1, v2, v4 = x[1], x[3], x[7]
    u1, u2, u4 = u[0] + d[0], u[1] + d[1], u[3] + d[3]
    s2, c2 = math.sin(x[2]), math.cos(x[2])
    i11, i12, i14, i22, i24, i44 = _minv(c2, th)
    i33 = 1.0 / p4
    cv = v1 * v2 + 0.5 * v2 * v2
    r1 = u1 + p2 * s2 * cv - b1 * v1
    r2 = u2 - 0.5 * p2 * s2 * v1 * v1 - b2 * v2
    r4 = u4 - b4 * v4
    a1 = i11 * r1 + i12 * r2 + i14 * r4
    a2 = i12 * r1 + i22 * r2 + i24 * r4
    w1 = -p2 * s2 * (a1 + 0.5 * a2) - p2 * c2 * cv
    w2 = -0.5 * p2 * s2 * a1 + 0.5 * p2 * c2 * v1 * v1
    h11, h12 = -p2 * s2 * v2 + b1, -p2 * s2 * (v1 + v2)
    h21, h22 = p2 * s2 * v1, b2
    A[0, 1] = A[2, 3] = A[4, 5] = A[6, 7] = 1.0
    A[1, 2] = -(i11 * w1 + i12 * w2)
    A[1, 1] = -(i11 * h11 + i12 * h21)
    A[1, 3] = -(i11 * h12 + i12 * h22)
    A[1, 7] = -i14 * b4
    A[3, 2] = -(i12 * w1 + i22 * w2)
    A[3, 1] = -(i12 * h11 + i22 * h21)
    A[3, 3] = -(i12 * h12 + i22 * h22)
    A[3, 7] = -i24 * b4
    A[7, 2] = -(i14 * w1 + i24 * w2)
    A[7, 1] = -(i14 * h11 + i24 * h21)
    A[7, 3] = -(i14 * h12 + i24 * h22)
    A[7, 7] = -i44 * b4
    A[5, 5] = -i33 * b3
    B[1, 0], B[1, 1], B[1, 3] = i11, i12, i14
    B[3, 0], B[3, 1], B[3, 3] = i12, i22, i24
    B[5, 2] = i33
    B[7, 0], B[7, 1], B[7, 3] = i14, i24, i44


@njit(**_JIT)
def jacobians_d(x, u, d, theta, g):
    """(A (8, 8), B (8, 4)) at (x, u) with the disturbance force d (4,); d x'/d d = B."""
    A = np.zeros((8, 8))
    B = np.zeros((8, 4))
    _jacobians_into(x, u, d, theta, g, A, B)
    return A, B


@njit(**_JIT)
def jacobians(x, u, theta, g):
    """(A (8, 8), B (8, 4)) = (df/dx + sum_i dg_i/dx u_i, g(x)), eq. (16)-(17)
    (ScaraModel.jacobians)."""
    return jacobians_d(x, u, _ZERO4, theta, g)


@njit(**_JIT)
def _rk4_into(x, u, d, th, g, h, out, k1, k2, k3, k4, xt):
    """One RK4 step of x (8) into out (8), u and d held (hinf_kalman_filter.rk4_step)."""
    n = 8
    _xdot_into(x, u, d, th, g, k1)
    for i in range(n):
        xt[i] = x[i] + 0.5 * h * k1[i]
    _xdot_into(xt, u, d, th, g, k2)
    for i in range(n):
        xt[i] = x[i] + 0.5 * h * k2[i]
    _xdot_into(xt, u, d, th, g, k3)
    for i in range(n):
        xt[i] = x[i] + h * k3[i]
    _xdot_into(xt, u, d, th, g, k4)
    c = h / 6.0
    for i in range(n):
        out[i] = x[i] + c * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])


@njit(**_JIT)
def rk4_step_d(x, u, d, theta, g, h):
    """x after one RK4 step of length h with u and the disturbance d held."""
    out = np.empty(8)
    w = np.empty((5, 8))
    _rk4_into(x, u, d, theta, g, h, out, w[0], w[1], w[2], w[3], w[4])
    return out


@njit(**_JIT)
def rk4_step(x, u, theta, g, h):
    """x after one RK4 step of length h with u held (hinf_kalman_filter.rk4_step)."""
    return rk4_step_d(x, u, _ZERO4, theta, g, h)


# ---------------------------------------------------------------------------- augmented
@njit(**_JIT)
def _augmented_parts(z, theta_nom, nd, npar):
    """(d, theta) of an augmented state z = [x, d (if nd), theta (if npar)]."""
    d = z[8:8 + N_DIST] if nd else _ZERO4
    off = 8 + (N_DIST if nd else 0)
    th = z[off:off + N_THETA] if npar else theta_nom
    return d, th


@njit(**_JIT)
def augmented_size(nd, npar):
    """n = 8 + 4 nd + 9 npar."""
    return 8 + (N_DIST if nd else 0) + (N_THETA if npar else 0)


@njit(**_JIT)
def augmented_xdot(z, u, theta_nom, g, nd, npar):
    """z' (n,) for z = [x (8), d (4) if nd, theta (9) if npar]; the appended states are
    random walks (zero derivative). Without npar the model uses theta_nom."""
    d, th = _augmented_parts(z, theta_nom, nd, npar)
    out = np.zeros(z.shape[0])
    _xdot_into(z, u, d, th, g, out)
    return out


@njit(**_JIT)
def augmented_rk4_step(z, u, theta_nom, g, h, nd, npar):
    """z after one RK4 step: x by RK4 with d and theta held, the appended states unchanged."""
    d, th = _augmented_parts(z, theta_nom, nd, npar)
    out = z.copy()
    w = np.empty((5, 8))
    _rk4_into(z, u, d, th, g, h, out, w[0], w[1], w[2], w[3], w[4])
    return out


@njit(**_JIT)
def _augmented_jacobians_into(z, u, theta_nom, g, nd, npar, A, B, work):
    """Fill zeroed A (n, n), B (n, 4); work (4, 9) + (4, 9) + 8 floats."""
    d, th = _augmented_parts(z, theta_nom, nd, npar)
    _jacobians_into(z, u, d, th, g, A, B)
    col = 8
    if nd:
        for r in range(1, 8, 2):  # d x'/d d = M^-1 on the velocity rows = B
            for j in range(N_DIST):
                A[r, col + j] = B[r, j]
        col += N_DIST
    if npar:
        J = work[0:4, :]
        _dqdd_dtheta_into(z, u, d, th, g, J, work[4:8, :], work[8, 0:4], work[8, 4:8])
        for i in range(4):
            for k in range(N_THETA):
                A[2 * i + 1, col + k] = J[i, k]


@njit(**_JIT)
def augmented_jacobians(z, u, theta_nom, g, nd, npar):
    """(A (n, n), B (n, 4)) of the augmented model: the physical block of
    :func:`jacobians_d`, the d columns M^-1, the theta columns -M^-1 Y(q, v, q'')."""
    n = z.shape[0]
    A = np.zeros((n, n))
    B = np.zeros((n, 4))
    _augmented_jacobians_into(z, u, theta_nom, g, nd, npar, A, B, np.empty((9, N_THETA)))
    return A, B


# ============================================================================ linear algebra
@njit(**_JIT)
def _matmul_into(A, B, out):
    """out = A @ B (loops; no BLAS call for tiny matrices)."""
    n, k = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            out[i, j] = 0.0
        for p in range(k):
            a = A[i, p]
            for j in range(m):
                out[i, j] += a * B[p, j]


@njit(**_JIT)
def _matmul_tn_into(A, B, out):
    """out = A.T @ B."""
    k, n = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            out[i, j] = 0.0
    for p in range(k):
        for i in range(n):
            a = A[p, i]
            for j in range(m):
                out[i, j] += a * B[p, j]


@njit(**_JIT)
def _matmul_nt_into(A, B, out):
    """out = A @ B.T."""
    n, k = A.shape
    m = B.shape[0]
    for i in range(n):
        for j in range(m):
            s = 0.0
            for p in range(k):
                s += A[i, p] * B[j, p]
            out[i, j] = s


@njit(**_JIT)
def _cholesky_ok(M, L):
    """Lower Cholesky factor of M into L; False (LAPACK dpotrf's info > 0) when a pivot is
    <= 0. A NaN pivot does not fail, as in the OpenBLAS dpotrf behind numpy.linalg.cholesky
    and scipy (measured): a NaN matrix passes the check and is caught as non-finite later."""
    n = M.shape[0]
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 0.0:
            return False
        ljj = math.sqrt(s)
        L[j, j] = ljj
        for i in range(j + 1, n):
            t = M[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / ljj
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(**_JIT)
def cholesky_ok(M):
    """True iff the Cholesky factorization of the symmetric M (lower triangle read) succeeds:
    the positivity check of HinfRiccatiSolver._certified and measurement_update."""
    return _cholesky_ok(M, np.empty_like(M))


@njit(**_JIT)
def _lu_inplace(A, piv, row):
    """LU with partial pivoting (LAPACK's pivot choice: first largest |a|), in place; row:
    work (n). Returns False on an exactly zero pivot (numpy.linalg.inv's LinAlgError)."""
    n = A.shape[0]
    for k in range(n):
        p = k
        big = abs(A[k, k])
        for i in range(k + 1, n):
            if abs(A[i, k]) > big:
                big = abs(A[i, k])
                p = i
        piv[k] = p
        if p != k:
            for j in range(n):
                t = A[k, j]
                A[k, j] = A[p, j]
                A[p, j] = t
        akk = A[k, k]
        if akk == 0.0:
            return False
        r = 1.0 / akk
        w = n - k - 1
        for j in range(w):  # a copy of the pivot row: the update loop then vectorizes
            row[j] = A[k, k + 1 + j]
        for i in range(k + 1, n):
            lik = A[i, k] * r
            A[i, k] = lik
            ri = A[i, k + 1:]  # (a test for lik == 0 here makes the loop 3-6x slower)
            for j in range(w):
                ri[j] -= lik * row[j]
    return True


@njit(**_JIT)
def _lu_solve_inplace(LU, piv, b):
    n = LU.shape[0]
    for k in range(n):
        p = piv[k]
        if p != k:
            t = b[k]
            b[k] = b[p]
            b[p] = t
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= LU[i, j] * b[j]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= LU[i, j] * b[j]
        b[i] = s / LU[i, i]


@njit(**_JIT)
def _inv_into(M, out, LU, piv):
    """out = M^-1 by LU with partial pivoting (numpy.linalg.inv); False if singular."""
    n = M.shape[0]
    LU[:, :] = M
    if not _lu_inplace(LU, piv, out[0]):
        return False
    # solve LU X = P I column by column, on rows of out^T for contiguous access
    for j in range(n):
        col = out[j]  # row j of out holds column j of the inverse, transposed below
        for i in range(n):
            col[i] = 0.0
        col[j] = 1.0
        _lu_solve_inplace(LU, piv, col)
    for i in range(n):
        for j in range(i + 1, n):
            t = out[i, j]
            out[i, j] = out[j, i]
            out[j, i] = t
    return True


@njit(**_JIT)
def inv(M):
    """(M^-1, ok): LU with partial pivoting; ok False on a singular M (numpy raises)."""
    n = M.shape[0]
    out = np.empty((n, n))
    ok = _inv_into(M, out, np.empty((n, n)), np.empty(n, np.int64))
    return out, ok


@njit(**_JIT)
def _inv_from_cholesky(L, out, Li):
    """out = (L L^T)^-1 = L^-T L^-1 from the lower factor L (exactly symmetric). Li: work.
    Row-oriented loops (contiguous, vectorizable)."""
    n = L.shape[0]
    for i in range(n):  # Li = L^-1 row by row: row i = (e_i - sum_k L_ik Li[k]) / L_ii
        for j in range(n):
            Li[i, j] = 0.0
        Li[i, i] = 1.0
        for k in range(i):
            a = L[i, k]
            for j in range(k + 1):
                Li[i, j] -= a * Li[k, j]
        d = 1.0 / L[i, i]
        for j in range(i + 1):
            Li[i, j] *= d
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
    for k in range(n):  # out = sum_k Li[k]^T Li[k], upper triangle
        for i in range(k + 1):
            a = Li[k, i]
            for j in range(i, k + 1):
                out[i, j] += a * Li[k, j]
    for i in range(n):
        for j in range(i):
            out[i, j] = out[j, i]


@njit(**_JIT)
def _inv_spd_into(M, out, L, Li, piv):
    """out = M^-1 by Cholesky when M is positive definite (half the work of LU), else by LU
    as numpy.linalg.inv; False if M is exactly singular (numpy's LinAlgError)."""
    if _cholesky_ok(M, L):
        _inv_from_cholesky(L, out, Li)
        return True
    return _inv_into(M, out, Li, piv)


# ============================================================================ Kalman filter
@njit(**_JIT)
def _matmul_skip_into(A, B, out):
    """out = A @ B, skipping the zero entries of A: exact when B is finite (0 * b = 0), and
    the filter's Phi and A are mostly zeros (the SCARA's A: 20 non-zeros of 64; the rows of
    the augmented states are zero)."""
    n, k = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            out[i, j] = 0.0
        for p in range(k):
            a = A[i, p]
            if a == 0.0:
                continue
            for j in range(m):
                out[i, j] += a * B[p, j]


@njit(**_JIT)
def _discretize_into(A, Ts, Phi, At, sparse):
    """Phi = I + A Ts + (A Ts)^2 / 2 (hinf_kalman_filter.discretize)."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            At[i, j] = A[i, j] * Ts
    if sparse:
        _matmul_skip_into(At, At, Phi)  # (A Ts)^2
    else:
        _matmul_into(At, At, Phi)
    for i in range(n):
        for j in range(n):
            Phi[i, j] = ((1.0 if i == j else 0.0) + At[i, j]) + 0.5 * Phi[i, j]


@njit(**_JIT)
def discretize(A, Ts):
    """Phi (n, n) = I + A Ts + (A Ts)^2 / 2."""
    n = A.shape[0]
    Phi = np.empty((n, n))
    _discretize_into(A, Ts, Phi, np.empty((n, n)), False)
    return Phi


@njit(**_JIT)
def _covariance_update_into(P, A, Qn, Ts, out, Phi, work):
    """out = Phi P Phi^T + Qn. With A and P finite the zeros of Phi are skipped (exact);
    otherwise dense, so that NaN and Inf propagate as in numpy."""
    n = P.shape[0]
    sparse = np.all(np.isfinite(A)) and np.all(np.isfinite(P))
    _discretize_into(A, Ts, Phi, work, sparse)
    if sparse:
        _matmul_skip_into(Phi, P, work)  # work = Phi P
        for i in range(n):               # out = (Phi P)^T, then Phi (Phi P)^T = (Phi P Phi^T)^T
            for j in range(n):
                out[i, j] = work[j, i]
        _matmul_skip_into(Phi, out, work)
        for i in range(n):
            for j in range(n):
                out[i, j] = work[j, i] + Qn[i, j]
    else:
        _matmul_into(Phi, P, work)
        _matmul_nt_into(work, Phi, out)
        for i in range(n):
            for j in range(n):
                out[i, j] += Qn[i, j]


@njit(**_JIT)
def kf_covariance_update(P, A, Qn, Ts):
    """P^- (n, n) = Phi P Phi^T + Qn with Phi = I + A Ts + (A Ts)^2 / 2."""
    n = P.shape[0]
    out = np.empty((n, n))
    _covariance_update_into(P, A, Qn, Ts, out, np.empty((n, n)), np.empty((n, n)))
    return out


@njit(**_JIT)
def kf_time_update_augmented(z, P, u, theta_nom, g, Ts, Qn, nd, npar):
    """(z^-, P^-) for the augmented state: RK4 over Ts for x (d, theta held), P^- with the
    augmented Jacobian. nd = npar = 0 is HinfKalmanFilter.time_update."""
    n = z.shape[0]
    A = np.zeros((n, n))
    B = np.zeros((n, 4))
    _augmented_jacobians_into(z, u, theta_nom, g, nd, npar, A, B, np.empty((9, N_THETA)))
    P_prior = np.empty((n, n))
    _covariance_update_into(P, A, Qn, Ts, P_prior, np.empty((n, n)), np.empty((n, n)))
    return augmented_rk4_step(z, u, theta_nom, g, Ts, nd, npar), P_prior


@njit(**_JIT)
def kf_time_update(x, P, u, theta, g, Ts, Qn):
    """(x^-, P^-) = HinfKalmanFilter.time_update(x, P, u) (eq. 104 with the RK4 propagation)."""
    return kf_time_update_augmented(x, P, u, theta, g, Ts, Qn, 0, 0)


@njit(**_JIT)
def kf_screen(x_prior, P_prior, y, Rn, gate, gated_run, resync_after):
    """HinfKalmanFilter.screen: (use, nonfinite, gated, resync) boolean (4,) and the
    innovation variances S (4,) = diag(C P^- C^T + R)."""
    use = np.empty(4, np.bool_)
    nonfinite = np.empty(4, np.bool_)
    gated = np.empty(4, np.bool_)
    resync = np.empty(4, np.bool_)
    S = np.empty(4)
    for c in range(4):
        k = 2 * c
        S[c] = P_prior[k, k] + Rn[c, c]
        finite = np.isfinite(y[c])
        outside = finite and abs(y[c] - x_prior[k]) > gate * math.sqrt(S[c])
        rs = outside and gated_run[c] >= resync_after
        gt = outside and not rs
        use[c] = finite and not gt
        nonfinite[c] = not finite
        gated[c] = gt
        resync[c] = rs
    return use, nonfinite, gated, resync, S


@njit(**_JIT)
def _measurement_update_into(x_prior, P_prior, y, use, Rn, W, theta, x_out, P_out, work, piv):
    """Information-form update into x_out, P_out. work: (5 n) x n floats at least, piv n ints.
    Returns (theta_ok, ok): ok False where numpy.linalg.inv would raise."""
    n = x_prior.shape[0]
    info = work[0:n]
    M = work[n:2 * n]
    L = work[2 * n:3 * n]
    Li = work[3 * n:4 * n]
    small = work[4 * n:5 * n]  # R of the used channels, its LU, R^-1, the innovations
    ch = np.empty(4, np.int64)
    m = 0
    for c in range(4):
        if use[c]:
            ch[m] = c
            m += 1
    flat = small.reshape(n * n)  # n >= 8: room for three 4x4 and a 4-vector
    Rs = flat[0:m * m].reshape((m, m))
    Rw = flat[16:16 + m * m].reshape((m, m))
    Rinv = flat[32:32 + m * m].reshape((m, m))
    innov = flat[48:48 + m]
    for a in range(m):
        for b in range(m):
            Rs[a, b] = Rn[ch[a], ch[b]]
    lu_piv = piv
    if not _inv_into(Rs, Rinv, Rw, lu_piv):
        return True, False
    if not _inv_spd_into(P_prior, info, L, Li, lu_piv):
        return True, False
    for a in range(m):
        for b in range(m):
            info[2 * ch[a], 2 * ch[b]] += Rinv[a, b]
    theta_ok = True
    done = False
    if theta > 0:
        for i in range(n):
            for j in range(n):
                M[i, j] = info[i, j] - theta * W[i, j]
        if _cholesky_ok(M, L):  # the positivity check of section 5.2; its factor gives M^-1
            _inv_from_cholesky(L, P_out, Li)
            done = True
        else:
            theta_ok = False
    if not done and not _inv_spd_into(info, P_out, L, Li, lu_piv):
        return theta_ok, False
    # P_out is symmetric by construction: 0.5 (P + P^T) of the numpy path is a no-op here
    # x = x^- + (P C^T R^-1) (y - C x^-)
    for a in range(m):
        innov[a] = y[ch[a]] - x_prior[2 * ch[a]]
    for i in range(n):
        s = 0.0
        for b in range(m):
            kib = 0.0
            for a in range(m):
                kib += P_out[i, 2 * ch[a]] * Rinv[a, b]
            s += kib * innov[b]
        x_out[i] = x_prior[i] + s
    return theta_ok, True


@njit(**_JIT)
def kf_measurement_update(x_prior, P_prior, y, use, Rn, W, theta):
    """HinfKalmanFilter.measurement_update(x_prior, P_prior, y, theta, channels=use) for any
    n >= 8 (the measured channels are x1, x3, x5, x7): M = P^-^-1 - theta W + C^T R^-1 C
    (theta = 0 and theta_ok False when the Cholesky of M fails), P = M^-1 symmetrized,
    x = x^- + P C^T R^-1 (y - C x^-). Returns (x, P, theta_ok, ok); ok False where numpy
    raises LinAlgError (a singular matrix)."""
    n = x_prior.shape[0]
    x = np.empty(n)
    P = np.empty((n, n))
    theta_ok, ok = _measurement_update_into(x_prior, P_prior, y, use, Rn, W, theta, x, P,
                                            np.empty((5 * n, n)), np.empty(n, np.int64))
    return x, P, theta_ok, ok


@njit(**_JIT)
def _kf_step_core(x, P, u, y, gated_run, first, theta_model, g, Ts, Qn, Rn, W, theta, gate, resync_after, P0,
                  nd, npar, x_out, P_out, inc, run):
    """kf_step into x_out (n), P_out (n, n), inc (7), run (4)."""
    n = x.shape[0]
    if first:
        xp = x.copy()
        Pp = P.copy()
    else:
        xp, Pp = kf_time_update_augmented(x, P, u, theta_model, g, Ts, Qn, nd, npar)
    use, nonfinite, gated, resync, S = kf_screen(xp, Pp, y, Rn, gate, gated_run, resync_after)
    theta_ok, ok = True, True
    if use.any():
        theta_ok, ok = _measurement_update_into(xp, Pp, y, use, Rn, W, theta, x_out, P_out,
                                                np.empty((5 * n, n)), np.empty(n, np.int64))
    else:
        x_out[:] = xp
        P_out[:, :] = Pp
    reset = not (ok and np.all(np.isfinite(x_out)) and np.all(np.isfinite(P_out)))
    if reset:  # restart from the measured positions with P0
        if np.all(np.isfinite(x)):
            x_out[:] = x
        else:
            x_out[:] = 0.0
        for c in range(4):
            if np.isfinite(y[c]):
                x_out[2 * c] = y[c]
        P_out[:, :] = P0
    inc[0] = 1.0
    inc[1] = 1.0 if nonfinite.any() else 0.0
    inc[2] = 0.0 if theta_ok else 1.0
    inc[3] = 1.0 if gated.any() else 0.0
    inc[4] = 1.0 if nonfinite.all() else 0.0
    inc[5] = 1.0 if resync.any() else 0.0
    inc[6] = 1.0 if reset else 0.0
    for c in range(4):
        run[c] = gated_run[c] + 1.0 if gated[c] else 0.0


@njit(**_JIT)
def kf_step(x, P, u, y, gated_run, first, theta_model, g, Ts, Qn, Rn, W, theta, gate, resync_after,
            P0, nd, npar):
    """One sample of HinfKalmanFilter._estimate for the (optionally augmented) state.

    Args: x (n), P (n, n): the last posterior; u (4), y (4); gated_run (4) consecutive gated
    samples per channel; first: no time update (the first sample); theta_model (9): the
    model parameters when npar = 0; Qn, W, P0 (n, n); Rn (4, 4); theta: the filter's theta.

    Returns (x (n), P (n, n), increments (7) of KF_COUNTERS, gated_run (4)).
    """
    n = x.shape[0]
    x_out = np.empty(n)
    P_out = np.empty((n, n))
    inc = np.empty(7)
    run = np.empty(4)
    _kf_step_core(x, P, u, y, gated_run, first, theta_model, g, Ts, Qn, Rn, W, theta, gate, resync_after, P0,
                  nd, npar, x_out, P_out, inc, run)
    return x_out, P_out, inc, run


#: kf_config layout: n, nd, npar, g, Ts, theta, gate, resync_after, theta_model (9), then
#: Qn (n*n), Rn (16), W (n*n), P0 (n*n)
_KF_HEAD = 17


def kf_config(Ts, theta, gate, resync_after, Qn, Rn, W, P0, theta_model, g, nd=0, npar=0) -> np.ndarray:
    """The filter's constants packed in one float64 vector for :func:`kf_step_into` (one
    argument to type-check instead of twelve)."""
    n = 8 + (N_DIST if nd else 0) + (N_THETA if npar else 0)
    mats = [np.asarray(M, float).reshape(-1) for M in (Qn, Rn, W, P0)]
    if [m.size for m in mats] != [n * n, 16, n * n, n * n]:
        raise ValueError(f"kf_config: Qn, W, P0 must be {n}x{n} and Rn 4x4")
    head = [n, int(bool(nd)), int(bool(npar)), g, Ts, theta, gate, resync_after]
    return np.concatenate([np.array(head, float), np.asarray(theta_model, float).reshape(9)] + mats)


def kf_out(n: int):
    """(out, x, P, inc, run): an output buffer for :func:`kf_step_into` and views of it."""
    out = np.zeros(n + n * n + 11)
    return out, out[:n], out[n:n + n * n].reshape(n, n), out[n + n * n:n + n * n + 7], out[n + n * n + 7:]


@njit(**_JIT)
def kf_step_into(cfg, x, P, u, y, gated_run, first, out):
    """:func:`kf_step` with the constants from :func:`kf_config` and the results written to
    out = [x (n), P (n*n), increments (7), gated_run (4)] (:func:`kf_out`): the hot path."""
    n = int(cfg[0])
    nd, npar = int(cfg[1]), int(cfg[2])
    o = _KF_HEAD
    Qn = cfg[o:o + n * n].reshape((n, n))
    o += n * n
    Rn = cfg[o:o + 16].reshape((4, 4))
    o += 16
    W = cfg[o:o + n * n].reshape((n, n))
    o += n * n
    P0 = cfg[o:o + n * n].reshape((n, n))
    x_out = out[0:n]
    P_out = out[n:n + n * n].reshape((n, n))
    inc = out[n + n * n:n + n * n + 7]
    run = out[n + n * n + 7:n + n * n + 11]
    _kf_step_core(x, P, u, y, gated_run, first, cfg[8:17], cfg[3], cfg[4], Qn, Rn, W, cfg[5], cfg[6], cfg[7], P0,
                  nd, npar, x_out, P_out, inc, run)


# ============================================================================ Riccati
@njit(**_JIT)
def hinf_quadratic_term(B, Rinv, LLt_rho2):
    """S (n, n) = 2 B R^-1 B^T - L L^T / rho^2 (HinfRiccatiSolver.quadratic_term)."""
    n, m = B.shape
    BR = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            s = 0.0
            for k in range(m):
                s += (2.0 * B[i, k]) * Rinv[k, j]
            BR[i, j] = s
    S = np.empty((n, n))
    _matmul_nt_into(BR, B, S)
    for i in range(n):
        for j in range(n):
            S[i, j] -= LLt_rho2[i, j]
    return S


@njit(**_JIT)
def _gain_into(B, Rinv, P, K, BtP):
    _matmul_tn_into(B, P, BtP)
    _matmul_into(Rinv, BtP, K)


@njit(**_JIT)
def hinf_gain(B, Rinv, P):
    """K (m, n) = R^-1 B^T P."""
    n, m = B.shape
    K = np.empty((m, n))
    _gain_into(B, Rinv, P, K, np.empty((m, n)))
    return K


# ---------------------------------------------------------------------------- Lyapunov
_ULP = 2.0 ** -52       # LAPACK dlamch('P')
_SAFMIN = 2.0 ** -1022  # LAPACK dlamch('S')


@njit(**_JIT)
def _householder(x0, x, m):
    """LAPACK dlarfg on (x0, x[0:m]): returns (beta, tau) and scales x in place to v[1:],
    so that (I - tau [1; v] [1; v]^T) [x0; x] = [beta; 0]."""
    xnorm = 0.0
    for i in range(m):
        xnorm += x[i] * x[i]
    xnorm = math.sqrt(xnorm)
    if xnorm == 0.0:
        return x0, 0.0
    beta = -math.copysign(math.hypot(x0, xnorm), x0)
    tau = (beta - x0) / beta
    s = 1.0 / (x0 - beta)
    for i in range(m):
        x[i] *= s
    return beta, tau


@njit(**_JIT)
def _hessenberg_into(H, Q, v):
    """H <- Q^T H Q upper Hessenberg by Householder reflections, Q (n, n) orthogonal
    (LAPACK dgehd2 + dorghr). v: work (n)."""
    n = H.shape[0]
    for i in range(n):
        for j in range(n):
            Q[i, j] = 0.0
        Q[i, i] = 1.0
    for k in range(n - 2):
        m = n - k - 2
        for i in range(m):
            v[i + 1] = H[k + 2 + i, k]
        beta, tau = _householder(H[k + 1, k], v[1:], m)
        if tau == 0.0:
            continue
        v[0] = 1.0
        H[k + 1, k] = beta
        for i in range(m):
            H[k + 2 + i, k] = 0.0
        for j in range(k + 1, n):  # from the left, rows k+1..n-1
            s = 0.0
            for i in range(m + 1):
                s += v[i] * H[k + 1 + i, j]
            s *= tau
            for i in range(m + 1):
                H[k + 1 + i, j] -= s * v[i]
        for i in range(n):  # from the right, columns k+1..n-1, and Q <- Q (I - tau v v^T)
            s = 0.0
            t = 0.0
            for j in range(m + 1):
                s += H[i, k + 1 + j] * v[j]
                t += Q[i, k + 1 + j] * v[j]
            s *= tau
            t *= tau
            for j in range(m + 1):
                H[i, k + 1 + j] -= s * v[j]
                Q[i, k + 1 + j] -= t * v[j]


@njit(**_JIT)
def _hqr_into(H, Z, v):
    """Real Schur form T of the upper Hessenberg H in place, Z <- Z U (H = U T U^T): the
    double-shift QR algorithm of LAPACK dlahqr (wantt, wantz; same deflation criterion,
    shifts, exceptional shifts and iteration limit), without the final standardization of
    the 2x2 blocks, which the Sylvester solve below does not need. v: work (3).
    Returns False if it does not converge (dlahqr's info > 0)."""
    n = H.shape[0]
    for j in range(n - 3):
        H[j + 2, j] = 0.0
        H[j + 3, j] = 0.0
    if n >= 3:
        H[n - 1, n - 3] = 0.0
    smlnum = _SAFMIN * (n / _ULP)
    itmax = 30 * max(10, n)
    kdefl = 0
    i = n - 1
    while i >= 0:
        l = 0
        converged = False
        for _its in range(itmax + 1):
            k = i  # look for a single small subdiagonal element
            while k > l:
                hkk1 = abs(H[k, k - 1])
                if hkk1 <= smlnum:
                    break
                tst = abs(H[k - 1, k - 1]) + abs(H[k, k])
                if tst == 0.0:
                    if k - 2 >= 0:
                        tst += abs(H[k - 1, k - 2])
                    if k + 1 <= n - 1:
                        tst += abs(H[k + 1, k])
                if hkk1 <= _ULP * tst:  # Ahues & Kressner's conservative criterion
                    ab = max(hkk1, abs(H[k - 1, k]))
                    ba = min(hkk1, abs(H[k - 1, k]))
                    aa = max(abs(H[k, k]), abs(H[k - 1, k - 1] - H[k, k]))
                    bb = min(abs(H[k, k]), abs(H[k - 1, k - 1] - H[k, k]))
                    s = aa + ab
                    if ba * (ab / s) <= max(smlnum, _ULP * (bb * (aa / s))):
                        break
                k -= 1
            l = k
            if l > 0:
                H[l, l - 1] = 0.0
            if l >= i - 1:  # a 1x1 or 2x2 block split off
                converged = True
                break
            kdefl += 1
            if kdefl % 20 == 0:  # exceptional shifts
                s = abs(H[i, i - 1]) + abs(H[i - 1, i - 2])
                h11 = 0.75 * s + H[i, i]
                h12 = -0.4375 * s
                h21 = s
                h22 = h11
            elif kdefl % 10 == 0:
                s = abs(H[l + 1, l]) + abs(H[l + 2, l + 1])
                h11 = 0.75 * s + H[l, l]
                h12 = -0.4375 * s
                h21 = s
                h22 = h11
            else:
                h11 = H[i - 1, i - 1]
                h21 = H[i, i - 1]
                h12 = H[i - 1, i]
                h22 = H[i, i]
            s = abs(h11) + abs(h12) + abs(h21) + abs(h22)
            if s == 0.0:
                rt1r = rt1i = rt2r = rt2i = 0.0
            else:
                h11 /= s
                h21 /= s
                h12 /= s
                h22 /= s
                tr = (h11 + h22) / 2.0
                det = (h11 - tr) * (h22 - tr) - h12 * h21
                rtdisc = math.sqrt(abs(det))
                if det >= 0.0:  # complex conjugate shifts
                    rt1r = tr * s
                    rt2r = rt1r
                    rt1i = rtdisc * s
                    rt2i = -rt1i
                else:  # real shifts: the one closer to h22, twice
                    rt1r = tr + rtdisc
                    rt2r = tr - rtdisc
                    if abs(rt1r - h22) <= abs(rt2r - h22):
                        rt1r = rt1r * s
                        rt2r = rt1r
                    else:
                        rt2r = rt2r * s
                        rt1r = rt2r
                    rt1i = rt2i = 0.0
            m = i - 2  # look for two consecutive small subdiagonal elements
            while True:
                h21s = H[m + 1, m]
                s = abs(H[m, m] - rt2r) + abs(rt2i) + abs(h21s)
                h21s = H[m + 1, m] / s
                v[0] = h21s * H[m, m + 1] + (H[m, m] - rt1r) * ((H[m, m] - rt2r) / s) - rt1i * (rt2i / s)
                v[1] = h21s * (H[m, m] + H[m + 1, m + 1] - rt1r - rt2r)
                v[2] = h21s * H[m + 2, m + 1]
                s = abs(v[0]) + abs(v[1]) + abs(v[2])
                v[0] /= s
                v[1] /= s
                v[2] /= s
                if m == l:
                    break
                h00 = abs(H[m, m - 1]) * (abs(v[1]) + abs(v[2]))
                h01 = _ULP * abs(v[0]) * (abs(H[m - 1, m - 1]) + abs(H[m, m]) + abs(H[m + 1, m + 1]))
                if h00 <= h01:
                    break
                m -= 1
            for k in range(m, i):  # the double-shift QR step: chase the bulge
                nr = min(3, i - k + 1)
                if k > m:
                    for r in range(nr):
                        v[r] = H[k + r, k - 1]
                beta, t1 = _householder(v[0], v[1:], nr - 1)
                v[0] = beta
                if k > m:
                    H[k, k - 1] = beta
                    H[k + 1, k - 1] = 0.0
                    if k < i - 1:
                        H[k + 2, k - 1] = 0.0
                elif m > l:
                    H[k, k - 1] = H[k, k - 1] * (1.0 - t1)
                v2 = v[1]
                t2 = t1 * v2
                if nr == 3:
                    v3 = v[2]
                    t3 = t1 * v3
                    for j in range(k, n):
                        s = H[k, j] + v2 * H[k + 1, j] + v3 * H[k + 2, j]
                        H[k, j] -= s * t1
                        H[k + 1, j] -= s * t2
                        H[k + 2, j] -= s * t3
                    for j in range(min(k + 3, i) + 1):
                        s = H[j, k] + v2 * H[j, k + 1] + v3 * H[j, k + 2]
                        H[j, k] -= s * t1
                        H[j, k + 1] -= s * t2
                        H[j, k + 2] -= s * t3
                    for j in range(n):
                        s = Z[j, k] + v2 * Z[j, k + 1] + v3 * Z[j, k + 2]
                        Z[j, k] -= s * t1
                        Z[j, k + 1] -= s * t2
                        Z[j, k + 2] -= s * t3
                else:
                    for j in range(k, n):
                        s = H[k, j] + v2 * H[k + 1, j]
                        H[k, j] -= s * t1
                        H[k + 1, j] -= s * t2
                    for j in range(i + 1):
                        s = H[j, k] + v2 * H[j, k + 1]
                        H[j, k] -= s * t1
                        H[j, k + 1] -= s * t2
                    for j in range(n):
                        s = Z[j, k] + v2 * Z[j, k + 1]
                        Z[j, k] -= s * t1
                        Z[j, k + 1] -= s * t2
        if not converged:
            return False
        kdefl = 0
        i = l - 1
    return True


@njit(**_JIT)
def _small_solve(Ms, b, m):
    """Ms[:m, :m] y = b[:m] (m <= 4) in place by Gaussian elimination with partial
    pivoting; False if singular."""
    for k in range(m):
        p = k
        big = abs(Ms[k, k])
        for r in range(k + 1, m):
            if abs(Ms[r, k]) > big:
                big = abs(Ms[r, k])
                p = r
        if not big > 0.0:
            return False
        if p != k:
            for c in range(m):
                t = Ms[k, c]
                Ms[k, c] = Ms[p, c]
                Ms[p, c] = t
            t = b[k]
            b[k] = b[p]
            b[p] = t
        for r in range(k + 1, m):
            f = Ms[r, k] / Ms[k, k]
            for c in range(k + 1, m):
                Ms[r, c] -= f * Ms[k, c]
            b[r] -= f * b[k]
    for k in range(m - 1, -1, -1):
        s = b[k]
        for c in range(k + 1, m):
            s -= Ms[k, c] * b[c]
        b[k] = s / Ms[k, k]
    return True


@njit(**_JIT)
def _quasi_triangular_lyapunov(T, C, Y, start):
    """Y with T^T Y + Y T = C for T upper quasi-triangular (a real Schur form) and C
    symmetric: block by block (1x1 and 2x2 diagonal blocks, each a system of <= 4
    unknowns), the upper blocks only, Y symmetric (Bartels-Stewart, as LAPACK dtrsyl with
    trana = 'T'). start: work (n + 1). False if a block system is singular."""
    n = T.shape[0]
    nb = 0
    i = 0
    while i < n:
        start[nb] = i
        nb += 1
        i += 2 if (i + 1 < n and T[i + 1, i] != 0.0) else 1
    start[nb] = n
    Ms = np.empty((4, 4))
    b = np.empty(4)
    for bi in range(nb):
        i0, i1 = start[bi], start[bi + 1]
        si = i1 - i0
        for bj in range(bi, nb):
            j0, j1 = start[bj], start[bj + 1]
            sj = j1 - j0
            if si == 1 and sj == 1:  # the scalar case, directly
                s = C[i0, j0]
                for k in range(i0):
                    s -= T[k, i0] * Y[k, j0]
                for k in range(j0):
                    s -= Y[i0, k] * T[k, j0]
                den = T[i0, i0] + T[j0, j0]
                if den == 0.0:
                    return False
                Y[i0, j0] = Y[j0, i0] = s / den
                continue
            for a in range(si):
                ia = i0 + a
                for c in range(sj):
                    jc = j0 + c
                    s = C[ia, jc]
                    for k in range(i0):
                        s -= T[k, ia] * Y[k, jc]
                    for k in range(j0):
                        s -= Y[ia, k] * T[k, jc]
                    e = a * sj + c
                    b[e] = s
                    for a2 in range(si):
                        for c2 in range(sj):
                            val = 0.0
                            if c2 == c:
                                val += T[i0 + a2, ia]
                            if a2 == a:
                                val += T[j0 + c2, jc]
                            Ms[e, a2 * sj + c2] = val
            if not _small_solve(Ms, b, si * sj):
                return False
            for a in range(si):
                for c in range(sj):
                    Y[i0 + a, j0 + c] = b[a * sj + c]
                    Y[j0 + c, i0 + a] = b[a * sj + c]
    return True


@njit(**_JIT)
def _lyapunov_schur_into(F, C, X, work, iwork):
    """X with F^T X + X F = (C + C^T) / 2, X symmetric: Bartels-Stewart on the real Schur
    form F = Z T Z^T (T^T Y + Y T = Z^T C Z, X = Z Y Z^T). work: 4 n x n floats, iwork
    n + 1 ints. False if QR does not converge or a block system is singular."""
    n = F.shape[0]
    H = work[0:n]
    Z = work[n:2 * n]
    Ct = work[2 * n:3 * n]
    tmp = work[3 * n:4 * n]
    for i in range(n):
        for j in range(n):
            H[i, j] = F[i, j]
    _hessenberg_into(H, Z, X[0])
    if not _hqr_into(H, Z, X[0]):
        return False
    for i in range(n):  # tmp = C_sym Z
        for j in range(n):
            tmp[i, j] = 0.0
        for k in range(n):
            c = 0.5 * (C[i, k] + C[k, i])
            for j in range(n):
                tmp[i, j] += c * Z[k, j]
    for i in range(n):  # Ct = Z^T tmp (symmetric: upper half, mirrored)
        for j in range(i, n):
            s = 0.0
            for k in range(n):
                s += Z[k, i] * tmp[k, j]
            Ct[i, j] = s
            Ct[j, i] = s
    if not _quasi_triangular_lyapunov(H, Ct, X, iwork):
        return False
    _matmul_into(Z, X, tmp)  # tmp = Z Y
    for i in range(n):       # X = tmp Z^T (symmetric)
        for j in range(i, n):
            s = 0.0
            for k in range(n):
                s += tmp[i, k] * Z[j, k]
            X[i, j] = s
            X[j, i] = s
    return True


@njit(**_JIT)
def lyapunov_schur(F, C):
    """(X, ok): X = X^T with F^T X + X F = (C + C^T) / 2 by Bartels-Stewart on a real Schur
    form computed here (Hessenberg reduction + LAPACK dlahqr's double-shift QR)."""
    n = F.shape[0]
    X = np.empty((n, n))
    ok = _lyapunov_schur_into(F, C, X, np.empty((4 * n, n)), np.empty(n + 1, np.int64))
    return X, ok


@njit(**_JIT)
def _sym_index(i, j, n):
    return i * n - (i * (i - 1)) // 2 + (j - i)


@njit(**_JIT)
def _lyapunov_kron_into(F, C, X, K, rhs, piv):
    """X (symmetric) with F^T X + X F = (C + C^T) / 2: the m = n(n+1)/2 unknowns X_ij,
    i <= j, by LU with partial pivoting of the symmetric Kronecker matrix K (m, m).
    rhs: work (2 m); piv (m) ints."""
    n = F.shape[0]
    K[:, :] = 0.0
    for i in range(n):
        for j in range(i, n):
            e = _sym_index(i, j, n)
            rhs[e] = 0.5 * (C[i, j] + C[j, i])
            for k in range(n):
                # (F^T X)_ij = sum_k F_ki X_kj ;  (X F)_ij = sum_k X_ik F_kj
                a, b = (k, j) if k <= j else (j, k)
                K[e, _sym_index(a, b, n)] += F[k, i]
                a, b = (i, k) if i <= k else (k, i)
                K[e, _sym_index(a, b, n)] += F[k, j]
    m = n * (n + 1) // 2
    if not _lu_inplace(K, piv, rhs[m:]):
        return False
    _lu_solve_inplace(K, piv, rhs)
    for i in range(n):
        for j in range(i, n):
            X[i, j] = X[j, i] = rhs[_sym_index(i, j, n)]
    return True


@njit(**_JIT)
def lyapunov_kron(F, C):
    """(X, ok): X = X^T with F^T X + X F = (C + C^T) / 2 by the symmetric Kronecker system
    of n(n+1)/2 unknowns and LU (O(n^6): 36 unknowns for n = 8, 78 for n = 12)."""
    n = F.shape[0]
    m = n * (n + 1) // 2
    X = np.empty((n, n))
    ok = _lyapunov_kron_into(F, C, X, np.empty((m, m)), np.empty(2 * m), np.empty(m, np.int64))
    return X, ok


@njit(**_JIT)
def _lyapunov_lapack_into(F, C, X, work):
    """X with F^T X + X F = C by LAPACK dgees + dtrsyl, exactly the routines of
    riccati.lyapunov (scipy's LAPACK). work: 4 n x n. Only for lyapunov_lapack."""
    n = F.shape[0]
    T = work[0:n]       # column-major F, then the Schur form T (column-major)
    Zc = work[n:2 * n]  # column-major Schur vectors: Zc[j, i] = Z[i, j]
    Ct = work[2 * n:3 * n]
    tmp = work[3 * n:4 * n]
    wr = np.empty(n)
    wi = np.empty(n)
    lwork = max(3 * n, 1)  # scipy's default
    wk = np.empty(lwork)
    ints = np.empty(8, np.int32)
    ints[0] = n       # n, lda, ldvs
    ints[1] = 0       # sdim
    ints[2] = lwork
    ints[3] = 0       # info
    ints[4] = 1       # isgn
    bwork = np.empty(max(n, 1), np.int32)  # also the (unreferenced) select argument
    chars = np.empty(4, np.uint8)
    chars[0] = 86  # 'V'
    chars[1] = 78  # 'N'
    chars[2] = 84  # 'T'
    for i in range(n):
        for j in range(n):
            T[j, i] = F[i, j]
    nptr = ints[0:1].ctypes
    _dgees(chars[0:1].ctypes, chars[1:2].ctypes, bwork.ctypes, nptr, T.ctypes, nptr, ints[1:2].ctypes,
           wr.ctypes, wi.ctypes, Zc.ctypes, nptr, wk.ctypes, ints[2:3].ctypes, bwork.ctypes,
           ints[3:4].ctypes)
    if ints[3] != 0:
        return False
    # Z^T C Z stored column-major for dtrsyl, i.e. the C array Z^T C^T Z = Zc (Zc C)^T
    _matmul_into(Zc, C, tmp)
    _matmul_nt_into(Zc, tmp, Ct)
    scale = np.empty(1)
    _dtrsyl(chars[2:3].ctypes, chars[1:2].ctypes, ints[4:5].ctypes, nptr, nptr, T.ctypes, nptr,
            T.ctypes, nptr, Ct.ctypes, nptr, scale.ctypes, ints[3:4].ctypes)
    if ints[3] < 0 or scale[0] == 0.0:
        return False
    # Ct holds Y column-major (the C array Y^T); X = Z (Y / scale) Z^T = Zc^T (Ct^T Zc) / scale
    _matmul_tn_into(Ct, Zc, tmp)
    _matmul_tn_into(Zc, tmp, X)
    if scale[0] != 1.0:
        for i in range(n):
            for j in range(n):
                X[i, j] /= scale[0]
    return True


@njit(**_JIT)
def _lyapunov_lapack(F, C):
    n = F.shape[0]
    X = np.empty((n, n))
    ok = _lyapunov_lapack_into(F, C, X, np.empty((4 * n, n)))
    return X, ok


def lyapunov_lapack(F, C):
    """(X, ok): F^T X + X F = C by scipy's LAPACK dgees + dtrsyl called from numba (the
    algorithm of riccati.lyapunov, without its Python overhead). A Python wrapper: the
    LAPACK symbols are registered on the first call. For comparison; the Newton kernels
    use :func:`lyapunov_schur`."""
    _register_lapack()
    return _lyapunov_lapack(F, C)


@njit(**_JIT)
def _fro2(M):
    s = 0.0
    for v in M.ravel():
        s += v * v
    return s


@njit(**_JIT)
def _residual_into(A, S, Q, P, PSP, AtP, tmp):
    """Fill PSP, AtP; return the Frobenius norms (|A^T P + P A + Q - P S P|, |A^T P|, |P S P|)."""
    n = A.shape[0]
    _matmul_into(P, S, tmp)
    _matmul_into(tmp, P, PSP)
    _matmul_tn_into(A, P, AtP)
    r = 0.0
    for i in range(n):
        for j in range(n):
            v = AtP[i, j] + AtP[j, i] + Q[i, j] - PSP[i, j]
            r += v * v
    return math.sqrt(r), math.sqrt(_fro2(AtP)), math.sqrt(_fro2(PSP))


@njit(**_JIT)
def riccati_residual(A, S, Q, P):
    """Frobenius norms (|A^T P + P A + Q - P S P|, |A^T P|, |P S P|): HinfRiccatiSolver._newton
    accepts P when the first is <= tol (2 |A^T P| + |Q| + |P S P|)."""
    n = A.shape[0]
    return _residual_into(A, S, Q, P, np.empty((n, n)), np.empty((n, n)), np.empty((n, n)))


LYAP_SCHUR = 0
LYAP_KRON = 1
LYAP_AUTO = 2
#: LYAP_AUTO solves a component of up to this many states by the Kronecker system, larger
#: ones by the real Schur form. Measured, random stable F: Kronecker 2.0 us against Schur
#: 4.3 us at 6 states, 6.0 against 9.9 at 8, 9.8 against 11.4 at 9, 16.6 against 14.5 at
#: 10; on the 9-state component of the n = 12 problem (integral states) Schur is ahead
#: (a Newton solve 26.5 against 28.7 us), so 9 goes to Schur.
KRON_MAX = 8


@njit(**_JIT)
def riccati_blocks(A, S, Q):
    """(label (n,), count): the connected components of the coupling graph of (A, S, Q),
    i ~ j when any of A_ij, A_ji, S_ij, S_ji, Q_ij, Q_ji is non-zero (NaN counts as
    non-zero), labelled 0..count-1 in order of their smallest index.

    A^T P + P A + Q - P S P = 0 then splits into one equation per component: each Newton
    step is a Lyapunov equation per component, and the stabilizing P is zero between
    components. The SCARA's quill decouples with the default weights (Q diagonal, R from
    M^-1 and L = I): 8 = 6 + 2 states, and 12 = 9 + 3 with integral states."""
    n = A.shape[0]
    parent = np.arange(n)
    for i in range(n):
        for j in range(i + 1, n):
            if A[i, j] != 0.0 or A[j, i] != 0.0 or S[i, j] != 0.0 or S[j, i] != 0.0 \
                    or Q[i, j] != 0.0 or Q[j, i] != 0.0:
                ri = i
                while parent[ri] != ri:
                    ri = parent[ri]
                rj = j
                while parent[rj] != rj:
                    rj = parent[rj]
                if ri != rj:
                    parent[max(ri, rj)] = min(ri, rj)
    label = np.empty(n, np.int64)
    count = 0
    for i in range(n):
        r = i
        while parent[r] != r:
            r = parent[r]
        if r == i:
            label[i] = count
            count += 1
        else:
            label[i] = label[r]
    return label, count


@njit(**_JIT)
def _block_order(label, count):
    """(order, start): the indices grouped by component (ascending within each) and the
    component boundaries in order."""
    n = label.shape[0]
    order = np.empty(n, np.int64)
    start = np.zeros(count + 1, np.int64)
    k = 0
    for b in range(count):
        start[b] = k
        for i in range(n):
            if label[i] == b:
                order[k] = i
                k += 1
    start[count] = n
    return order, start


@njit(**_JIT)
def _lyapunov_blocks_into(F, C, X, order, start, count, method, buf, ibuf):
    """X with F^T X + X F = (C + C^T) / 2 component by component (F, C zero between the
    components), X zero between them. buf: floats for the largest component (see
    newton_kleinman), ibuf: ints."""
    n = F.shape[0]
    for i in range(n):
        for j in range(n):
            X[i, j] = 0.0
    for b in range(count):
        i0 = start[b]
        nb = start[b + 1] - i0
        sq = nb * nb
        Fb = buf[0:sq].reshape((nb, nb))
        Cb = buf[sq:2 * sq].reshape((nb, nb))
        Xb = buf[2 * sq:3 * sq].reshape((nb, nb))
        for a in range(nb):
            ia = order[i0 + a]
            for c in range(nb):
                ic = order[i0 + c]
                Fb[a, c] = F[ia, ic]
                Cb[a, c] = C[ia, ic]
        if method == LYAP_KRON or (method == LYAP_AUTO and nb <= KRON_MAX):
            m = nb * (nb + 1) // 2
            Kb = buf[3 * sq:3 * sq + m * m].reshape((m, m))
            rhs = buf[3 * sq + m * m:3 * sq + m * m + 2 * m]
            ok = _lyapunov_kron_into(Fb, Cb, Xb, Kb, rhs, ibuf[0:m])
        else:
            Wb = buf[3 * sq:7 * sq].reshape((4 * nb, nb))
            ok = _lyapunov_schur_into(Fb, Cb, Xb, Wb, ibuf[0:nb + 1])
        if not ok:
            return False
        for a in range(nb):
            ia = order[i0 + a]
            for c in range(nb):
                X[ia, order[i0 + c]] = Xb[a, c]
    return True


@njit(**_JIT)
def newton_kleinman(A, S, Q, Q_norm, P0, tol, max_iter, method):
    """HinfRiccatiSolver._newton: Newton-Kleinman from P0, at least one step, each
    (A - S P)^T P' + P' (A - S P) = -Q - P S P, stopping when the Frobenius residual is
    <= tol (2 |A^T P| + Q_norm + |P S P|). method: LYAP_SCHUR (0), LYAP_KRON (1) or
    LYAP_AUTO (2, the faster of the two for each component's size, see KRON_MAX).

    The Lyapunov equations are solved per component of :func:`riccati_blocks` (P0's
    entries between components, rounding noise of the solver that produced it, are
    dropped): the same iterates in exact arithmetic, a third of the work for the SCARA.

    Returns (P, converged, iterations, ok); ok False where the Lyapunov solver fails."""
    n = A.shape[0]
    label, count = riccati_blocks(A, S, Q)
    order, start = _block_order(label, count)
    nmax = 0
    for b in range(count):
        nmax = max(nmax, start[b + 1] - start[b])
    m = nmax * (nmax + 1) // 2
    buf = np.empty(3 * nmax * nmax + max(m * m + 2 * m, 4 * nmax * nmax))
    ibuf = np.empty(max(m, nmax + 1), np.int64)
    P = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            P[i, j] = P0[i, j] if label[i] == label[j] else 0.0
    PSP = np.empty((n, n))
    AtP = np.empty((n, n))
    tmp = np.empty((n, n))
    F = np.empty((n, n))
    Cm = np.empty((n, n))
    X = np.empty((n, n))
    _matmul_into(P, S, tmp)
    _matmul_into(tmp, P, PSP)
    for it in range(max_iter):
        _matmul_into(S, P, tmp)
        for i in range(n):
            for j in range(n):
                F[i, j] = A[i, j] - tmp[i, j]
                Cm[i, j] = -Q[i, j] - PSP[i, j]
        if not _lyapunov_blocks_into(F, Cm, X, order, start, count, method, buf, ibuf):
            return P, False, it + 1, False
        for i in range(n):
            for j in range(n):
                P[i, j] = 0.5 * (X[i, j] + X[j, i])
        r, atp, psp = _residual_into(A, S, Q, P, PSP, AtP, tmp)
        if r <= tol * (2.0 * atp + Q_norm + psp):
            return P, True, it + 1, True
    return P, False, max_iter, True


@njit(**_JIT)
def _certified(A, B, Rinv, P, K, work):
    """HinfRiccatiSolver._certified; K (m, n) receives R^-1 B^T P. work: 4 n x n."""
    n, m = B.shape
    L = work[0:n]
    if not _cholesky_ok(P, L):
        return False
    _gain_into(B, Rinv, P, K, work[n:n + m])
    Acl = work[2 * n:3 * n]
    _matmul_into(B, K, Acl)
    for i in range(n):
        for j in range(n):
            Acl[i, j] = A[i, j] - Acl[i, j]
    AclP = work[3 * n:4 * n]
    _matmul_tn_into(Acl, P, AclP)
    for i in range(n):
        for j in range(n):
            Acl[i, j] = -(AclP[i, j] + AclP[j, i])
    return _cholesky_ok(Acl, L)


@njit(**_JIT)
def riccati_certified(A, B, Rinv, P):
    """P > 0 and -((A - B K)^T P + P (A - B K)) > 0 by Cholesky, K = R^-1 B^T P
    (HinfRiccatiSolver._certified)."""
    n, m = B.shape
    return _certified(A, B, Rinv, P, np.empty((m, n)), np.empty((4 * n, n)))


RICCATI_ACCEPTED = 0
RICCATI_VALIDATE = 1
RICCATI_FALLBACK = 2


@njit(**_JIT)
def riccati_warm(A, B, Rinv, LLt_rho2, Q, Q_norm, P_guess, tol, max_newton, method):
    """The warm-started path of HinfRiccatiSolver.solve (P_guess finite).

    Returns (P, K, status, iterations): status RICCATI_ACCEPTED (0): Newton converged, P is
    finite, certified and within 10 % of P_guess; RICCATI_VALIDATE (1): converged and
    certified but not near P_guess, accept only if validate_hinf_solution passes;
    RICCATI_FALLBACK (2): use the reference solver. K = R^-1 B^T P."""
    n, m = B.shape
    S = hinf_quadratic_term(B, Rinv, LLt_rho2)
    P, converged, iters, ok = newton_kleinman(A, S, Q, Q_norm, P_guess, tol, max_newton, method)
    K = np.empty((m, n))
    if not (ok and converged and np.all(np.isfinite(P))):
        return P, K, RICCATI_FALLBACK, iters
    if not _certified(A, B, Rinv, P, K, np.empty((4 * n, n))):
        return P, K, RICCATI_FALLBACK, iters
    dmax = 0.0
    pmax = 0.0
    for i in range(n):
        for j in range(n):
            dmax = max(dmax, abs(P[i, j] - P_guess[i, j]))
            pmax = max(pmax, abs(P[i, j]))
    status = RICCATI_ACCEPTED if dmax <= 0.1 * pmax else RICCATI_VALIDATE
    return P, K, status, iters


def _riccati_decide(solver, A, B, P, K, status, iters):
    """The Python half of HinfRiccatiSolver.solve after :func:`riccati_warm` (status and
    iterations from it; status RICCATI_FALLBACK without a warm start): validation or the
    reference solver, and the solver's ``stats``. Returns (P, K); raises RiccatiError."""
    from scara_drake.riccati import RiccatiError, solve_hinf_riccati, validate_hinf_solution

    solver.stats["newton_iterations"] += int(iters)
    if status == RICCATI_VALIDATE:
        try:
            validate_hinf_solution(A, B, solver.Q, solver.R, solver.rho, solver.L, P)
            status = RICCATI_ACCEPTED
        except RiccatiError:
            status = RICCATI_FALLBACK
    if status == RICCATI_ACCEPTED:
        solver.stats["newton"] += 1
        return P, K
    P = solve_hinf_riccati(A, B, solver.Q, solver.R, solver.rho, solver.L, method=solver.fallback)
    solver.stats["fallback"] += 1
    return P, hinf_gain(B, solver.Rinv, P)


def riccati_solve(solver, A, B, P_guess=None, method=LYAP_AUTO):
    """HinfRiccatiSolver.solve(A, B, P_guess) with the warm-started path compiled.

    ``solver`` is a :class:`scara_drake.riccati.HinfRiccatiSolver` (its validated weights,
    tolerances and ``stats`` are used and updated the same way). The decisions that need
    eigenvalues (validate_hinf_solution when P moved more than 10 %) and the reference
    solver stay in Python. Returns (P, K) with K = R^-1 B^T P; raises RiccatiError as
    ``solver.solve``."""
    if solver.warm_start and P_guess is not None and np.all(np.isfinite(P_guess)):
        P, K, status, iters = riccati_warm(A, B, solver.Rinv, solver.LLt_rho2, solver.Q, solver._Q_norm,
                                           P_guess, solver.newton_tol, solver.max_newton, method)
        return _riccati_decide(solver, A, B, P, K, status, iters)
    return _riccati_decide(solver, A, B, None, None, RICCATI_FALLBACK, 0)


# ============================================================================ controller
@njit(**_JIT)
def feedforward(x_ref, a_ref, a_prev, theta, g, Ts, midpoint):
    """NonlinearHinfController.feedforward: u_ref = M(q_d) q_d'' + C + G + d~ at the
    reference, extrapolated to t_k + Ts/2 when ``midpoint`` (a_prev: the last a_ref)."""
    q = np.empty(4)
    v = np.empty(4)
    a = np.empty(4)
    if midpoint:
        h = 0.5 * Ts
        hh = 0.5 * h * h
        for i in range(4):
            q[i] = x_ref[2 * i] + h * x_ref[2 * i + 1] + hh * a_ref[i]
            v[i] = x_ref[2 * i + 1] + h * a_ref[i]
            a[i] = a_ref[i] + 0.5 * (a_ref[i] - a_prev[i])
    else:
        for i in range(4):
            q[i] = x_ref[2 * i]
            v[i] = x_ref[2 * i + 1]
            a[i] = a_ref[i]
    return inverse_dynamics(q, v, a, theta, g)


@njit(**_JIT)
def controller_linearize_solve(x_hat, u_prev, P_prev, theta, g, Rinv, LLt_rho2, Q, Q_norm, tol,
                               max_newton, method):
    """Linearize at (x_hat, u_prev) and run :func:`riccati_warm` from P_prev.

    Returns (A, B, P, K, status, iterations); status as riccati_warm, or RICCATI_FALLBACK
    when P_prev is all zero or not finite (no warm start) or x_hat is not finite."""
    n = 8
    A = np.zeros((n, n))
    B = np.zeros((n, 4))
    _jacobians_into(x_hat, u_prev, _ZERO4, theta, g, A, B)
    if not (np.all(np.isfinite(x_hat)) and np.all(np.isfinite(P_prev)) and np.any(P_prev != 0.0)):
        return A, B, P_prev.copy(), np.zeros((4, n)), RICCATI_FALLBACK, 0
    P, K, status, iters = riccati_warm(A, B, Rinv, LLt_rho2, Q, Q_norm, P_prev, tol, max_newton, method)
    return A, B, P, K, status, iters


@njit(**_JIT)
def _controller_output_core(x_hat, x_ref, a_ref, a_prev, u_prev, K, P, theta, g, Ts, u_limit, use_ff, midpoint,
                            u):
    """controller_output into u (4); returns (V, nonfinite, saturated)."""
    n = 8
    e = np.empty(n)
    for i in range(n):
        e[i] = x_hat[i] - x_ref[i]
    for r in range(4):
        s = 0.0
        for j in range(n):
            s += -K[r, j] * e[j]
        u[r] = s
    if use_ff:
        ff = feedforward(x_ref, a_ref, a_prev, theta, g, Ts, midpoint)
        for r in range(4):
            u[r] += ff[r]
    nonfinite = not np.all(np.isfinite(u))
    if nonfinite:
        if np.all(np.isfinite(u_prev)):
            u[:] = u_prev
        else:
            u[:] = 0.0
    saturated = False
    for r in range(4):
        c = min(max(u[r], -u_limit[r]), u_limit[r])
        if c != u[r]:
            saturated = True
        u[r] = c
    V = 0.0
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += (0.5 * e[j]) * P[j, i]
        V += s * e[i]
    if not np.isfinite(V):
        V = 0.0
    return V, nonfinite, saturated


@njit(**_JIT)
def controller_output(x_hat, x_ref, a_ref, a_prev, u_prev, K, P, theta, g, Ts, u_limit, use_ff,
                      midpoint):
    """The torque of NonlinearHinfController._update (all states tracked, all inputs
    actuated) from the gain K (4, 8) and P (8, 8): u = u_ff - K e, a non-finite u replaced
    by u_prev, clipped to u_limit. a_prev: the previous a_ref (a_ref itself on the first
    update). Returns (u (4), V, nonfinite, saturated)."""
    u = np.empty(4)
    V, nonfinite, saturated = _controller_output_core(x_hat, x_ref, a_ref, a_prev, u_prev, K, P, theta, g, Ts,
                                                      u_limit, use_ff, midpoint, u)
    return u, V, nonfinite, saturated


#: controller_step_into status: x_hat is not finite; the last K, P are kept and u computed
#: with them (NonlinearHinfController counts a riccati failure)
CONTROLLER_NONFINITE_STATE = 3
#: controller_config layout: n, m, method, tol, Q_norm, max_newton, g, Ts, feedforward,
#: midpoint, theta (9), u_limit (4), then R^-1 (m*m), L L^T / rho^2 (n*n), Q (n*n)
_CTRL_HEAD = 23
#: controller_out layout: u (4), V, nonfinite, saturated, Newton iterations, K (4*8),
#: P (8*8), A (8*8), B (8*4)
_CTRL_OUT = 8 + 32 + 64 + 64 + 32


def controller_config(solver, theta_model, g, Ts, u_limit, feedforward=True, midpoint=True,
                      method=LYAP_AUTO) -> np.ndarray:
    """The controller's constants packed in one float64 vector for
    :func:`controller_step_into`; ``solver`` is the HinfRiccatiSolver (8 states, 4 inputs)
    whose validated weights and tolerances are used."""
    if solver.Q.shape != (8, 8) or solver.R.shape != (4, 4):
        raise ValueError("controller_config: all 8 states tracked and all 4 inputs actuated only")
    head = [8, 4, method, solver.newton_tol, solver._Q_norm, solver.max_newton, g, Ts, float(bool(feedforward)),
            float(bool(midpoint))]
    parts = [np.array(head, float), np.asarray(theta_model, float).reshape(9),
             np.broadcast_to(np.asarray(u_limit, float), (4,))]
    parts += [np.asarray(M, float).reshape(-1) for M in (solver.Rinv, solver.LLt_rho2, solver.Q)]
    return np.concatenate(parts)


def controller_out():
    """(out, views): an output buffer for :func:`controller_step_into` and a dict of views
    u (4), K (4, 8), P (8, 8), A (8, 8), B (8, 4) into it (V, the flags and the Newton
    iterations are out[4], out[5:7], out[7])."""
    out = np.zeros(_CTRL_OUT)
    views = {"u": out[0:4], "K": out[8:40].reshape(4, 8), "P": out[40:104].reshape(8, 8),
             "A": out[104:168].reshape(8, 8), "B": out[168:200].reshape(8, 4)}
    return out, views


@njit(**_JIT)
def _controller_views(cfg, out):
    Rinv = cfg[_CTRL_HEAD:_CTRL_HEAD + 16].reshape((4, 4))
    LLt = cfg[_CTRL_HEAD + 16:_CTRL_HEAD + 80].reshape((8, 8))
    Q = cfg[_CTRL_HEAD + 80:_CTRL_HEAD + 144].reshape((8, 8))
    K = out[8:40].reshape((4, 8))
    P = out[40:104].reshape((8, 8))
    A = out[104:168].reshape((8, 8))
    B = out[168:200].reshape((8, 4))
    return Rinv, LLt, Q, K, P, A, B


@njit(**_JIT)
def controller_output_into(cfg, x_hat, x_ref, a_ref, a_prev, u_prev, out):
    """The torque, V and flags into out from the K and P already in out (after the Python
    fallback wrote them there, see :func:`controller_step_into`)."""
    _, _, _, K, P, _, _ = _controller_views(cfg, out)
    V, nonfinite, saturated = _controller_output_core(x_hat, x_ref, a_ref, a_prev, u_prev, K, P, cfg[10:19],
                                                      cfg[6], cfg[7], cfg[19:23], cfg[8] != 0.0, cfg[9] != 0.0,
                                                      out[0:4])
    out[4] = V
    out[5] = 1.0 if nonfinite else 0.0
    out[6] = 1.0 if saturated else 0.0


@njit(**_JIT)
def controller_step_into(cfg, x_hat, x_ref, a_ref, a_prev, u_prev, P_prev, K_prev, out):
    """One NonlinearHinfController._update (all states tracked, all inputs actuated) with
    the constants of :func:`controller_config`, into out (:func:`controller_out`): the hot
    path. a_prev: the previous a_ref (a_ref itself on the first update); P_prev, K_prev: the
    last valid solution (P_prev all zero: none yet).

    Returns the status: RICCATI_ACCEPTED (0): K, P, u, V and the flags are in out;
    RICCATI_VALIDATE (1) or RICCATI_FALLBACK (2): the warm start needs the Python decisions
    (A, B and the Newton P are in out; then write K, P, or K_prev, P_prev on a RiccatiError,
    into out and call :func:`controller_output_into`); CONTROLLER_NONFINITE_STATE (3):
    x_hat is not finite, out holds K_prev, P_prev and the torque computed with them."""
    Rinv, LLt, Q, K, P, A, B = _controller_views(cfg, out)
    A[:, :] = 0.0
    B[:, :] = 0.0
    out[7] = 0.0
    if not np.all(np.isfinite(x_hat)):
        K[:, :] = K_prev
        P[:, :] = P_prev
        controller_output_into(cfg, x_hat, x_ref, a_ref, a_prev, u_prev, out)
        return CONTROLLER_NONFINITE_STATE
    _jacobians_into(x_hat, u_prev, _ZERO4, cfg[10:19], cfg[6], A, B)
    if not (np.all(np.isfinite(P_prev)) and np.any(P_prev != 0.0)):
        P[:, :] = P_prev
        return RICCATI_FALLBACK
    Pn, Kn, status, iters = riccati_warm(A, B, Rinv, LLt, Q, cfg[4], P_prev, cfg[3], int(cfg[5]), int(cfg[2]))
    P[:, :] = Pn
    K[:, :] = Kn
    out[7] = iters
    if status == RICCATI_ACCEPTED:
        controller_output_into(cfg, x_hat, x_ref, a_ref, a_prev, u_prev, out)
    return status


class ControllerStep:
    """NonlinearHinfController._update's arithmetic as one call (all states tracked, all
    inputs actuated): :func:`controller_step_into`, and in the rare case the Python
    decisions of HinfRiccatiSolver.solve (``solver.stats`` updated as by ``solve``).

    ``step(x_hat, x_ref, a_ref, a_prev, u_prev, P_prev, K_prev)`` returns
    (u, V, K, P, riccati_failed, nonfinite, saturated); u, K, P are views of one buffer,
    overwritten by the next call."""

    def __init__(self, solver, theta_model, g, Ts, u_limit, feedforward=True, midpoint=True, method=LYAP_AUTO):
        self.solver = solver
        self.cfg = controller_config(solver, theta_model, g, Ts, u_limit, feedforward, midpoint, method)
        self.out, self.views = controller_out()

    def step(self, x_hat, x_ref, a_ref, a_prev, u_prev, P_prev, K_prev):
        from scara_drake.riccati import RiccatiError

        out, v = self.out, self.views
        status = controller_step_into(self.cfg, x_hat, x_ref, a_ref, a_prev, u_prev, P_prev, K_prev, out)
        failed = status == CONTROLLER_NONFINITE_STATE
        if status == RICCATI_ACCEPTED:
            self.solver.stats["newton"] += 1
            self.solver.stats["newton_iterations"] += int(out[7])
        elif not failed:
            try:
                P, K = _riccati_decide(self.solver, v["A"], v["B"], v["P"].copy(), v["K"].copy(), status, out[7])
            except RiccatiError:
                P, K, failed = P_prev, K_prev, True
            v["P"][:] = P
            v["K"][:] = K
            controller_output_into(self.cfg, x_hat, x_ref, a_ref, a_prev, u_prev, out)
        return v["u"], out[4], v["K"], v["P"], failed, out[5] != 0.0, out[6] != 0.0


def warm_up(readonly: bool = True) -> float:
    """Compile, or load from the on-disk cache, the hot-path kernels (kf_step_into,
    controller_step_into, controller_output_into) for the argument types the systems use:
    writeable arrays and, with ``readonly``, the read-only views that Drake's
    ``get_value()`` returns (numba compiles a separate specialization for those). Call it
    once before starting worker processes, so that they load the cache instead of all
    compiling it at once. Returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    th = np.array([1.4, 0.9, 0.3, 2.5, 1.25e-3, 1.0, 0.5, 2.0, 0.01])
    eye8 = np.eye(8)
    for ro in ((False, True) if readonly else (False,)):
        def arr(a, ro=ro):
            a = np.array(a, dtype=float)
            a.flags.writeable = not ro
            return a

        x, P = arr(np.full(8, 0.1)), arr(1e-3 * eye8)
        cfg = kf_config(1e-3, 0.01, 10.0, 5, 1e-6 * eye8, 1e-8 * np.eye(4), eye8, 1e-3 * eye8, th, 9.81)
        out = kf_out(8)[0]
        kf_step_into(cfg, x, P, np.zeros(4), np.full(4, 0.1), arr(np.zeros(4)), False, out)

        class _Solver:  # the fields controller_config reads
            Q, R, Rinv, LLt_rho2 = eye8, np.eye(4), np.eye(4), eye8 / 400.0
            newton_tol, _Q_norm, max_newton = 1e-6, 8.0 ** 0.5, 6

        ccfg = controller_config(_Solver, th, 9.81, 1e-3, np.full(4, 100.0))
        cout = controller_out()[0]
        z4 = np.zeros(4)
        controller_step_into(ccfg, np.full(8, 0.1), np.zeros(8), z4, z4, arr(z4), P, arr(np.zeros((4, 8))), cout)
        controller_output_into(ccfg, np.full(8, 0.1), np.zeros(8), z4, z4, arr(z4), cout)
    return time.perf_counter() - t0
