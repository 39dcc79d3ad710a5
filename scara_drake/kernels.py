"""Compiled (numba) kernels for the per-sample arithmetic of the filter and the controller.

Everything here is ``@njit(cache=True)`` on float64 arrays and scalars. Each kernel equals a
numpy/scipy path of the project to <= 1e-12 relative (tests/test_kernels.py); the numpy path
is the reference and stays selectable (``kernels=False`` on the systems, or the environment
variable ``SCARA_DRAKE_KERNELS=0``, :mod:`scara_drake.fastpath`).

Parameters are explicit, so that the filter can estimate them:

    theta = (p1, p2, p3, p4, p5, b1, b2, b3, b4)      (:func:`theta_from_params`)

with p1..p5 of eq. (2)-(3) and the viscous friction b1..b4; the gravity g is a separate
scalar. States are in the paper's order x = [q1, v1, q2, v2, q3, v3, q4, v4] (eq. 11).

Model (= :class:`scara_drake.model.ScaraModel` at the same parameters): ``accelerations``,
``xdot`` (eq. 13), ``jacobians`` (eq. 16-17), ``inverse_dynamics`` (eq. 1), ``mass_matrix``
(eq. 2), ``mass_matrix_inverse`` (eq. 4), ``regressor`` (Y theta = M a + C + G + d~),
``accelerations_theta_jacobian`` (-M^-1 Y), ``rk4_step``; the ``*_d`` variants add a
generalized disturbance force d to the input. ``augmented_*``: the filter's model on
z = [x, d, theta].

Kalman filter (:class:`~scara_drake.systems.hinf_kalman_filter.HinfKalmanFilter`, eq.
103-104 with the augmentation, Joseph form, partial update, NIS hold, projection and garrote):
``kf_config(kf)`` packs the filter's constants, ``kf_step_into(cfg, memory, y, u, out)`` is
one sample of ``HinfKalmanFilter.step`` + ``for_controller``, for the plain 8-state filter
and with parameters, forces or both.

Riccati (A^T P + P A + Q - P S P = 0, S = c B R^-1 B^T - L L^T / rho^2, eq. 82/90):
``hinf_quadratic_term``, ``hinf_gain``, ``riccati_blocks`` (the decoupled components),
``lyapunov_schur`` (Bartels-Stewart on a real Schur form computed here) and
``lyapunov_kron`` (the symmetric Kronecker system), ``newton_kleinman``,
``riccati_certified``, ``riccati_warm`` (the warm-started path of HinfRiccatiSolver.solve)
and ``riccati_solve``, a Python drop-in for HinfRiccatiSolver.solve around it.

Controller (:class:`~scara_drake.systems.hinf_controller.NonlinearHinfController`, every
state tracked and every input actuated; the consistent design at u_ref and the printed one
at u(t - Ts)): ``controller_config(ctrl)``, ``controller_solve_inplace`` (linearize, warm
Newton-Kleinman, certificate) and ``controller_output_inplace`` (gain, feedforward, the
held-torque guard), and :class:`ControllerKernel` around them with the Python decisions
(validation, scipy, rho back-off) for the rare periods the warm start does not settle.

Numba's dispatch costs ~50 ns per array argument, so the constants are packed in one vector
and the results written into the caller's arrays. Importing this module compiles nothing;
each kernel is compiled, or loaded from the on-disk cache, on its first call (``warm_up()``
does all the hot-path ones), and numba itself is imported then (:mod:`scara_drake.jit`), so
a process that runs the ahead-of-time compiled hot path (:mod:`scara_drake.compiled`) uses
the layouts and helpers here without numba. Numba's cache is per source file and does not
notice a change in another file, so every kernel and everything it calls lives in this one
file.
"""

from __future__ import annotations

import math

import numpy as np

from scara_drake.jit import njit  # numba.njit, imported on a kernel's first call (jit.py)

_JIT = dict(cache=True, nogil=True, error_model="numpy")

#: indices of the measured positions (and of the positions in the state)
POSITIONS = np.array([0, 2, 4, 6])
N_THETA = 9
N_DIST = 4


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
def _pivot(A, k, n):
    """Partial pivoting: the row p in k..n-1 with the largest |A[p, k]| (the first on ties;
    k when A[k, k] is NaN)."""
    p = k
    big = abs(A[k, k])
    for i in range(k + 1, n):
        if abs(A[i, k]) > big:
            big = abs(A[i, k])
            p = i
    return p


@njit(**_JIT)
def _lu_inplace(A, piv, row):
    """LU with partial pivoting (LAPACK's pivot choice: first largest |a|), in place; row:
    work (n). Returns False on an exactly zero pivot (numpy.linalg.inv's LinAlgError)."""
    n = A.shape[0]
    for k in range(n):
        p = _pivot(A, k, n)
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



# ============================================================================ Riccati
@njit(**_JIT)
def hinf_quadratic_term(B, Rinv, LLt_rho2, factor):
    """S (n, n) = c B R^-1 B^T - L L^T / rho^2, c = ``factor`` (2 as printed in eq. 82, 1 for
    the cost (80) itself: HinfRiccatiSolver.quadratic_term)."""
    n, m = B.shape
    BR = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            s = 0.0
            for k in range(m):
                s += (factor * B[i, k]) * Rinv[k, j]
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
    """K (m, n) = R^-1 B^T P (eq. 81)."""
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
        p = _pivot(Ms, k, m)
        if not abs(Ms[p, k]) > 0.0:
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
            return P, False, it, False  # as HinfRiccatiSolver._newton: a failed step is not counted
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
def riccati_warm(A, B, Rinv, LLt_rho2, Q, Q_norm, P_guess, tol, max_newton, method, factor):
    """The warm-started path of HinfRiccatiSolver.solve (P_guess finite).

    Returns (P, K, status, iterations): status RICCATI_ACCEPTED (0): Newton converged, P is
    finite, certified and within 10 % of P_guess; RICCATI_VALIDATE (1): converged and
    certified but not near P_guess, accept only if validate_hinf_solution passes;
    RICCATI_FALLBACK (2): use the reference solver. K = R^-1 B^T P."""
    n, m = B.shape
    S = hinf_quadratic_term(B, Rinv, LLt_rho2, factor)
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



# ============================================================================ Kalman filter step
#: the filter's counters (hinf_kalman_filter.KF_COUNTERS), in its memory after z and P
N_KF_COUNTERS = 10
#: kf_config head: n, forces, parameters, g, Ts, theta, gate, resync_after, hold_nis, partial,
#: significance, freeze_after, rest_speed; then theta_nominal, lower, upper bounds (9 each),
#: Qn (n*n), Rn (16), W (n*n), P0 (n*n)
_KF_HEAD = 13


def kf_memory_size(n: int) -> int:
    """The filter's memory: z (n), P (n*n), counters (10), gated run (4), blind (1), frozen
    run (4), last y (4)."""
    return n + n * n + N_KF_COUNTERS + 13


def kf_out_size(n: int) -> int:
    """kf_step_into's out: the new memory, theta_c (9), d_hat (4)."""
    return kf_memory_size(n) + N_THETA + N_DIST


def kf_config(kf) -> np.ndarray:
    """The constants of a :class:`~scara_drake.systems.hinf_kalman_filter.HinfKalmanFilter`
    packed in one float64 vector for :func:`kf_step_into`."""
    lo, hi = kf.theta_bounds
    if np.any(kf.W[8:]) or np.any(kf.W[:, 8:]):
        raise ValueError("kf_config: W must act on the 8 states only")
    head = [kf.n, float(kf.forces), float(kf.parameters), kf.model.params.g, kf.Ts, kf.theta, kf.gate,
            kf.resync_after, kf.hold_nis, kf.partial, kf.significance, kf.freeze_after, kf.rest_speed]
    parts = [np.array(head, float), kf.theta_nominal, lo, hi, kf.Qn, kf.Rn, kf.W, kf.P0]
    return np.concatenate([np.asarray(p, float).ravel() for p in parts])


@njit(**_JIT)
def _garrote_into(theta, P, t0, th_nom, k, out):
    """theta_c = nominal + garrote(theta - nominal, sd, k), sd = sqrt(max(P_ii, 0)) on the
    parameters' diagonal from row t0 (HinfKalmanFilter.for_controller)."""
    for i in range(N_THETA):
        var = P[t0 + i, t0 + i]
        if var < 0.0:
            var = 0.0
        ksd = k * math.sqrt(var)
        delta = theta[i] - th_nom[i]
        factor = 0.0
        if abs(delta) > ksd:
            r = ksd / (delta if delta != 0.0 else 1.0)
            factor = 1.0 - r * r
        out[i] = th_nom[i] + delta * factor


@njit(**_JIT)
def plausible(th):
    """ScaraModel.plausible: p1..p5 > 0, b >= 0 and the (theta1, theta2, theta4) block of M
    positive definite at cos(theta2) = -1 and +1 (by Cholesky, as eigvalsh's min > 0)."""
    return _plausible_into(th, np.empty((3, 3)), np.empty((3, 3)))


@njit(**_JIT)
def _plausible_into(th, M, L):
    """:func:`plausible` with M, L: work (3, 3)."""
    for i in range(5):  # (NaN passes, as min() <= 0 in ScaraModel.plausible)
        if th[i] <= 0.0:
            return False
    for i in range(5, 9):
        if th[i] < 0.0:
            return False
    p1, p2, p3, p5 = th[0], th[1], th[2], th[4]
    for c2 in (-1.0, 1.0):
        M[0, 0], M[0, 1], M[0, 2] = p1 + p2 * c2, p3 + 0.5 * p2 * c2, -p5
        M[1, 0], M[1, 1], M[1, 2] = M[0, 1], p3, -p5
        M[2, 0], M[2, 1], M[2, 2] = -p5, -p5, p5
        if not _cholesky_ok(M, L):
            return False
    return True


@njit(**_JIT)
def _all_finite(a):
    """np.all(np.isfinite(a)), without the boolean temporary."""
    for v in a.flat:
        if not np.isfinite(v):
            return False
    return True


@njit(**_JIT)
def _kf_scratch_size(n):
    """kf_step_into's float work in values for n augmented states: five (n, n), (n, 8), four
    (4, n), two n-vectors, and the small ones (th 9, force 4, Bx 32, J and its work 2 x 36 + 8,
    rk 40, nu 4, S 16, LU 16, xs 4, tc 9, _hinf_correction's 5 x 64, plausible's 2 x 9)."""
    return 5 * n * n + 26 * n + 9 + 4 + 32 + 2 * 36 + 8 + 40 + 4 + 16 + 16 + 4 + 9 + 5 * 64 + 18


@njit(**_JIT)
def _small_lu_solve(S, b, m, LU, piv, row):
    """x with S[:m, :m] x = b[:m] by LU with partial pivoting (np.linalg.solve), into b;
    False when a pivot is exactly 0 (numpy's LinAlgError)."""
    Lm = LU[:m, :m]
    for i in range(m):
        for j in range(m):
            Lm[i, j] = S[i, j]
    if not _lu_inplace(Lm, piv[:m], row):
        return False
    _lu_solve_inplace(Lm, piv[:m], b[:m])
    return True


@njit(**_JIT)
def kf_step_into(cfg, mem, y, u, out):
    """One sample of HinfKalmanFilter.step (eq. 103-104, augmented) from the stored memory,
    y(t_k) and the torque u of the last period, with the constants of :func:`kf_config`.

    out (kf_out_size(n)) receives the memory after the update (what ``_update`` stores: z, P,
    counters incremented, gated run, blind, frozen run, y), then theta_c (9, the output
    ``theta_hat``: the garrote of the estimate, HinfKalmanFilter.for_controller) and d_hat
    (4, zeros without forces)."""
    n = int(cfg[0])
    nd = cfg[1] != 0.0
    npar = cfg[2] != 0.0
    g, Ts, theta = cfg[3], cfg[4], cfg[5]
    gate, resync_after, hold_nis, partial, k_sig, freeze_after = cfg[6], cfg[7], cfg[8], cfg[9], cfg[10], cfg[11]
    rest_speed = cfg[12]
    o = _KF_HEAD
    th_nom = cfg[o:o + 9]
    lo = cfg[o + 9:o + 18]
    hi = cfg[o + 18:o + 27]
    o += 27
    nn = n * n
    Qn = cfg[o:o + nn].reshape((n, n))
    Rn = cfg[o + nn:o + nn + 16].reshape((4, 4))
    W = cfg[o + nn + 16:o + 2 * nn + 16].reshape((n, n))
    P0 = cfg[o + 2 * nn + 16:o + 3 * nn + 16].reshape((n, n))
    t0 = 8 + (N_DIST if nd else 0)  # first parameter row

    z_last = mem[0:n]
    P_last = mem[n:n + nn].reshape((n, n))
    c0 = n + nn
    counters = mem[c0:c0 + 10]
    grun = mem[c0 + 10:c0 + 14]
    blind = mem[c0 + 14]
    frun = mem[c0 + 15:c0 + 19]
    y_last = mem[c0 + 19:c0 + 23]
    msize = c0 + 23
    z = out[0:n]
    P = out[n:n + nn].reshape((n, n))
    cnt_out = out[c0:c0 + 10]
    grun_out = out[c0 + 10:c0 + 14]
    frun_out = out[c0 + 15:c0 + 19]
    ylast_out = out[c0 + 19:c0 + 23]
    theta_c = out[msize:msize + 9]
    d_out = out[msize + 9:msize + 13]

    first = counters[0] == 0.0
    # every temporary of the sample carved from three buffers (float, bool, int): one allocation
    # each instead of ~40 (in the loop the allocator's calls cost more than the arithmetic)
    fw = np.empty(_kf_scratch_size(n))
    bw = np.zeros(16, np.bool_)
    iw = np.empty(n + 4, np.int64)
    o = 0
    zp = fw[o:o + n]
    o += n
    Pp = fw[o:o + nn].reshape((n, n))
    o += nn
    work = fw[o:o + nn].reshape((n, n))
    o += nn
    work2 = fw[o:o + nn].reshape((n, n))
    o += nn
    F = fw[o:o + nn].reshape((n, n))
    o += nn
    Pn_buf = fw[o:o + nn].reshape((n, n))
    o += nn
    TW = fw[o:o + 8 * n].reshape((n, 8))
    o += 8 * n
    X = fw[o:o + 4 * n].reshape((4, n))
    o += 4 * n
    K0 = fw[o:o + 4 * n].reshape((n, 4))
    o += 4 * n
    K0T = fw[o:o + 4 * n].reshape((4, n))
    o += 4 * n
    Kg_buf = fw[o:o + 4 * n].reshape((n, 4))
    o += 4 * n
    row = fw[o:o + n]
    o += n
    th = fw[o:o + 9]
    o += 9
    force = fw[o:o + 4]
    o += 4
    Bx = fw[o:o + 32].reshape((8, 4))
    o += 32
    J = fw[o:o + 36].reshape((4, N_THETA))
    o += 36
    Jy = fw[o:o + 36].reshape((4, N_THETA))
    o += 36
    Jv = fw[o:o + 4]
    Ja = fw[o + 4:o + 8]
    o += 8
    rk = fw[o:o + 40].reshape((5, 8))
    o += 40
    nu = fw[o:o + 4]
    o += 4
    Su = fw[o:o + 16].reshape((4, 4))
    o += 16
    LU = fw[o:o + 16].reshape((4, 4))
    o += 16
    xs = fw[o:o + 4]
    o += 4
    tc = fw[o:o + 9]
    o += 9
    hw = fw[o:o + 5 * 64].reshape((5, 8, 8))  # _hinf_correction's 8 x 8 work
    o += 5 * 64
    M3 = fw[o:o + 9].reshape((3, 3))
    L3 = fw[o + 9:o + 18].reshape((3, 3))
    frozen, fin, use, gated = bw[0:4], bw[4:8], bw[8:12], bw[12:16]
    piv, ch = iw[:n], iw[n:n + 4]
    any_frozen = False
    for c in range(4):
        frun_out[c] = frun[c] + 1.0 if (np.isfinite(y[c]) and y[c] == y_last[c]) else 0.0
        frozen[c] = freeze_after > 0 and frun_out[c] >= freeze_after
        any_frozen = any_frozen or frozen[c]

    # ---- time update (eq. 104; E22): z^- by RK4 at theta, P^- = Phi P Phi^T + Qn
    if first:
        zp[:] = z_last
        Pp[:, :] = P_last
    else:
        if npar:
            if blind > 0:  # blind: the model at theta_c
                _garrote_into(z_last[t0:t0 + 9], P_last, t0, th_nom, k_sig, th)
            else:
                th[:] = z_last[t0:t0 + 9]
        else:
            th[:] = th_nom
        for i in range(4):
            force[i] = u[i] + (z_last[8 + i] if nd else 0.0)
        F[:, :] = 0.0
        Bx[:, :] = 0.0
        _jacobians_into(z_last, force, _ZERO4, th, g, F, Bx)
        if nd:  # dx'/dd = g(x)
            for r in range(1, 8, 2):
                for j in range(N_DIST):
                    F[r, 8 + j] = Bx[r, j]
        if npar:  # dx'/dtheta = [0; -M^-1 Y(q, v, q'')]
            _dqdd_dtheta_into(z_last, force, _ZERO4, th, g, J, Jy, Jv, Ja)
            for i in range(4):
                for k in range(N_THETA):
                    F[2 * i + 1, t0 + k] = J[i, k]
        if _all_finite(F) and _all_finite(P_last):
            _propagate_into(P_last, F, Qn, Ts, Pp, work, work2)
        else:  # dense, so that NaN and Inf propagate as in numpy
            _covariance_update_into(P_last, F, Qn, Ts, Pp, work, work2)
        zp[:] = z_last
        _rk4_into(z_last, force, _ZERO4, th, g, Ts, zp, rk[0], rk[1], rk[2], rk[3], rk[4])

    # ---- screen: finite, not frozen, inside the gate (or resynced); NIS of the used channels
    nu[:] = 0.0
    m = 0
    any_rejected, all_rejected, any_gated, any_resync = False, True, False, False
    for c in range(4):
        fin[c] = np.isfinite(y[c]) and not frozen[c]
        if fin[c]:
            nu[c] = y[c] - zp[2 * c]
        outside = fin[c] and abs(nu[c]) > gate * math.sqrt(Pp[2 * c, 2 * c] + Rn[c, c])
        rs = outside and grun[c] >= resync_after
        gated[c] = outside and not rs
        use[c] = fin[c] and not gated[c]
        any_rejected = any_rejected or not fin[c]
        all_rejected = all_rejected and not fin[c]
        any_gated = any_gated or gated[c]
        any_resync = any_resync or rs
        if use[c]:
            ch[m] = c
            m += 1
    for a in range(m):
        for b in range(m):
            Su[a, b] = Pp[2 * ch[a], 2 * ch[b]] + Rn[ch[a], ch[b]]
    nis = 0.0
    if m > 0:
        for a in range(m):
            xs[a] = nu[ch[a]]
        if _small_lu_solve(Su, xs, m, LU, piv, row):
            for a in range(m):
                nis += nu[ch[a]] * xs[a]
        else:
            nis = np.nan

    # ---- measurement update (eq. 103): Joseph form, then the H-infinity correction
    theta_ok, reset, projected, held = True, False, False, False
    if m > 0:
        held = npar and nis > hold_nis
        rest = False  # HinfKalmanFilter.at_rest: hold the parameters only motion reveals
        if npar and rest_speed > 0.0:
            rest = True
            for i in range(4):
                if not abs(zp[2 * i + 1]) < rest_speed:
                    rest = False
        # K0 = P^- C^T S^-1: solve S X = C P^- (m x n), K0 = X^T
        if not _lu_inplace_m(Su, LU, m, piv, row):
            reset = True
        else:
            for j in range(n):
                for a in range(m):
                    row[a] = Pp[2 * ch[a], j]
                _lu_solve_inplace(LU[:m, :m], piv[:m], row[:m])
                for a in range(m):
                    X[a, j] = row[a]
            for i in range(n):
                for a in range(m):
                    K0[i, a] = X[a, i]
            if npar:
                scale = 0.0 if held else partial
                for i in range(t0, t0 + N_THETA):
                    for a in range(m):
                        K0[i, a] *= scale
                if rest:  # all but p4 (index 3), the quill's gravity: MOTION_PARAMETERS
                    for k in range(N_THETA):
                        if k != 3:
                            for a in range(m):
                                K0[t0 + k, a] = 0.0
            # P0 = (I - K0 C) P^- (I - K0 C)^T + K0 R K0^T, row by row (K0 C has m non-zero columns)
            T = work
            for i in range(n):
                for j in range(n):
                    T[i, j] = Pp[i, j]
                for a in range(m):
                    c = K0[i, a]
                    r = 2 * ch[a]
                    for j in range(n):
                        T[i, j] -= c * Pp[r, j]
            for a in range(m):
                for j in range(n):
                    K0T[a, j] = K0[j, a]
            P0m = work2
            for i in range(n):
                for j in range(n):
                    P0m[i, j] = T[i, j]
                for a in range(m):  # - T[i, r_a] K0[j, a] + (K0 R)[i, a] K0[j, a]
                    kr = 0.0
                    for b in range(m):
                        kr += K0[i, b] * Rn[ch[b], ch[a]]
                    c = T[i, 2 * ch[a]] - kr
                    for j in range(n):
                        P0m[i, j] -= c * K0T[a, j]
            Kg = K0
            Pn = P0m
            if theta > 0:
                theta_ok, fine = _hinf_correction(P0m, K0, m, W, theta, Pn_buf, Kg_buf, piv, row, hw, TW)
                if not fine:
                    reset = True  # numpy's inv of P0 raises: the step resets
                elif theta_ok:
                    Kg = Kg_buf
                    Pn = Pn_buf
            if not reset:
                for i in range(n):
                    s = 0.0
                    if not (rest and t0 <= i < t0 + N_THETA and i != t0 + 3):  # held at rest, after eq. 103's K too
                        for a in range(m):
                            s += Kg[i, a] * (y[ch[a]] - zp[2 * ch[a]])
                    z[i] = zp[i] + s
                for i in range(n):
                    for j in range(n):
                        P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
                if npar:  # bounds and plausibility, else the prior's theta (HinfKalmanFilter._project)
                    for i in range(N_THETA):
                        v = z[t0 + i]  # np.clip: NaN stays NaN
                        if v < lo[i]:
                            v = lo[i]
                        if v > hi[i]:
                            v = hi[i]
                        tc[i] = v
                    if np.isnan(tc[0]) or np.isnan(tc[1]) or np.isnan(tc[2]) or np.isnan(tc[4]):
                        reset = True  # numpy's eigvalsh of M raises on NaN: the step resets
                    else:
                        if not _plausible_into(tc, M3, L3):
                            tc[:] = zp[t0:t0 + 9]
                        for i in range(N_THETA):
                            if tc[i] != z[t0 + i]:
                                projected = True
                            z[t0 + i] = tc[i]
    else:
        z[:] = zp
        P[:, :] = Pp

    if not reset:
        reset = not (_all_finite(z) and _all_finite(P))
    if reset:  # restart from the measured positions with P0 and the nominal parameters
        if _all_finite(z_last):
            z[:] = z_last
        else:
            z[:] = 0.0
        for c in range(4):
            if np.isfinite(y[c]):
                z[2 * c] = y[c]
        if nd:
            z[8:12] = 0.0
        if npar:
            z[t0:t0 + 9] = th_nom
        P[:, :] = P0

    cnt_out[0] = counters[0] + 1.0
    cnt_out[1] = counters[1] + (1.0 if any_rejected else 0.0)
    cnt_out[2] = counters[2] + (0.0 if theta_ok else 1.0)
    cnt_out[3] = counters[3] + (1.0 if any_gated else 0.0)
    cnt_out[4] = counters[4] + (1.0 if (all_rejected and not any_frozen) else 0.0)
    cnt_out[5] = counters[5] + (1.0 if any_resync else 0.0)
    cnt_out[6] = counters[6] + (1.0 if reset else 0.0)
    cnt_out[7] = counters[7] + (1.0 if held else 0.0)
    cnt_out[8] = counters[8] + (1.0 if projected else 0.0)
    cnt_out[9] = counters[9] + (1.0 if any_frozen else 0.0)
    for c in range(4):
        grun_out[c] = grun[c] + 1.0 if gated[c] else 0.0
        ylast_out[c] = y[c]
        d_out[c] = z[8 + c] if nd else 0.0
    out[c0 + 14] = blind + 1.0 if m == 0 else 0.0
    if npar:
        _garrote_into(z[t0:t0 + 9], P, t0, th_nom, k_sig, theta_c)
    else:
        theta_c[:] = th_nom


@njit(**_JIT)
def _hinf_correction(P0, K0, m, W, theta, P_out, K_out, piv, row, hw, TW):
    """P = (P0^-1 - theta W)^-1 = G P0 and K = G K0 with G = (I - theta P0 W)^-1 (eq. 103),
    for W zero outside the 8 x 8 state block (as the filter's): then I - theta P0 W is block
    lower triangular and G = [[G8, 0], [theta P0_r8 W8 G8, I]], G8 = (I - theta P0_88 W8)^-1.
    The positivity of P0^-1 - theta W (section 5.2) is checked on its Schur complement:
    for P0 > 0 it holds iff P0_88^-1 - theta W8 > 0, i.e. (P0_88 = L L^T) iff
    I - theta L^T W8 L > 0, by Cholesky, without an inverse; the numpy path checks the
    Cholesky of the symmetrized inverse of the full P0 (the same decision but within rounding
    of the boundary). Returns (theta_ok, fine): fine False where P0_88 is exactly singular
    (the numpy path's inv raises), theta_ok False where the check fails or G8 is singular
    (the numpy path then keeps K0, P0). hw: work (5, 8, 8); TW: work (n, 8)."""
    n = P0.shape[0]
    info, LU, P88, WL, Gm = hw[0], hw[1], hw[2], hw[3], hw[4]
    for i in range(8):
        for j in range(8):
            P88[i, j] = P0[i, j]
    if _cholesky_ok(P88, LU):
        # P88 = L L^T > 0: P88^-1 - theta W8 > 0 iff I - theta L^T W8 L > 0 (congruence by L)
        for i in range(8):
            for j in range(8):
                s = 0.0
                for k in range(j, 8):
                    s += W[i, k] * LU[k, j]
                WL[i, j] = s
        for i in range(8):
            for j in range(i + 1):
                s = 0.0
                for k in range(i, 8):
                    s += LU[k, i] * WL[k, j]
                v = (1.0 if i == j else 0.0) - theta * s
                info[i, j] = v
                info[j, i] = v
        if not _cholesky_ok(info, WL):
            return False, True
    else:  # not positive definite: as the numpy path, by the inverse (singular: it raises)
        if not _inv_into(P88, info, LU, piv[:8]):
            return True, False
        for i in range(8):
            for j in range(8):
                info[i, j] -= theta * W[i, j]
        for i in range(8):
            for j in range(i + 1):
                v = 0.5 * (info[i, j] + info[j, i])
                info[i, j] = v
                info[j, i] = v
        if not _cholesky_ok(info, LU):
            return False, True
    # TW = theta P0[:, :8] W8
    for i in range(n):
        for j in range(8):
            s = 0.0
            for k in range(8):
                s += (theta * P0[i, k]) * W[k, j]
            TW[i, j] = s
    for i in range(8):
        for j in range(8):
            Gm[i, j] = (1.0 if i == j else 0.0) - TW[i, j]
    G8 = info
    if not _inv_gauss_jordan(Gm, G8, LU):
        return False, True
    for i in range(8):  # rows of the states: G8 [P0_8*, K0_8*]
        for j in range(n):
            P_out[i, j] = 0.0
        for a in range(m):
            K_out[i, a] = 0.0
        for k in range(8):
            c = G8[i, k]
            for j in range(n):
                P_out[i, j] += c * P0[k, j]
            for a in range(m):
                K_out[i, a] += c * K0[k, a]
    for i in range(8, n):  # the other rows: theta P0_r8 W8 (G8 X_8*) + X_r*
        for j in range(n):
            P_out[i, j] = P0[i, j]
        for a in range(m):
            K_out[i, a] = K0[i, a]
        for k in range(8):
            c = TW[i, k]
            for j in range(n):
                P_out[i, j] += c * P_out[k, j]
            for a in range(m):
                K_out[i, a] += c * K_out[k, a]
    return True, True


@njit(**_JIT)
def _propagate_into(P, F, Qn, Ts, out, D, E):
    """out = Phi P Phi^T + Qn (eq. 104) with Phi = I + F Ts + (F Ts)^2 / 2 = I + D, for F zero
    below row 8 (the filter's: the appended states are random walks) and finite: then D is
    zero below row 8 and Phi P Phi^T = P + D P + P D^T + D P D^T needs 8-row products only.
    D, E: work (n, n)."""
    n = P.shape[0]
    At = E
    for i in range(8):
        for j in range(n):
            At[i, j] = F[i, j] * Ts
    for i in range(8):  # D = At + (At At) / 2: rows 0..7 of At only meet rows 0..7
        for j in range(n):
            D[i, j] = 0.0
        for k in range(8):
            a = At[i, k]
            if a != 0.0:
                for j in range(n):
                    D[i, j] += a * At[k, j]
        for j in range(n):
            D[i, j] = At[i, j] + 0.5 * D[i, j]
    DP = E
    for i in range(8):  # D P (8 x n)
        for j in range(n):
            DP[i, j] = 0.0
        for k in range(n):
            a = D[i, k]
            if a != 0.0:
                for j in range(n):
                    DP[i, j] += a * P[k, j]
    for i in range(n):
        for j in range(n):
            out[i, j] = P[i, j] + Qn[i, j]
    for i in range(8):
        for j in range(n):
            out[i, j] += DP[i, j]
    for i in range(n):  # P D^T (n x 8)
        for j in range(8):
            s = 0.0
            for k in range(n):
                s += P[i, k] * D[j, k]
            out[i, j] += s
    for i in range(8):  # D P D^T (8 x 8)
        for j in range(8):
            s = 0.0
            for k in range(n):
                s += DP[i, k] * D[j, k]
            out[i, j] += s


@njit(**_JIT)
def _inv_gauss_jordan(M, out, A):
    """out = M^-1 by Gauss-Jordan elimination with partial pivoting (n <= 8 here; ~3x
    :func:`_inv_into`); A: work (n, n). False on an exactly zero pivot."""
    n = M.shape[0]
    for i in range(n):
        for j in range(n):
            A[i, j] = M[i, j]
            out[i, j] = 1.0 if i == j else 0.0
    for k in range(n):
        p = _pivot(A, k, n)
        if p != k:
            for j in range(n):
                t = A[k, j]
                A[k, j] = A[p, j]
                A[p, j] = t
                t = out[k, j]
                out[k, j] = out[p, j]
                out[p, j] = t
        akk = A[k, k]
        if akk == 0.0:
            return False
        r = 1.0 / akk
        for j in range(n):
            A[k, j] *= r
            out[k, j] *= r
        for i in range(n):
            if i != k:
                f = A[i, k]
                if f != 0.0:
                    for j in range(n):
                        A[i, j] -= f * A[k, j]
                        out[i, j] -= f * out[k, j]
    return True


@njit(**_JIT)
def _lu_inplace_m(S, LU, m, piv, row):
    """LU of S[:m, :m] into LU[:m, :m] (partial pivoting); False on an exactly zero pivot."""
    for i in range(m):
        for j in range(m):
            LU[i, j] = S[i, j]
    return _lu_inplace(LU[:m, :m], piv[:m], row)


@njit(**_JIT)
def _matmul_skip_right_into(A, W, c, out):
    """out = (c A) @ W, skipping the zero entries of W (exact for finite A: the filter's W is
    zero outside the 8 states)."""
    n = A.shape[0]
    k = W.shape[0]
    mcols = W.shape[1]
    for i in range(n):
        for j in range(mcols):
            out[i, j] = 0.0
    for p in range(k):
        for j in range(mcols):
            w = W[p, j]
            if w == 0.0:
                continue
            for i in range(n):
                out[i, j] += (c * A[i, p]) * w


def _riccati_decide(solver, A, B, P, K, status, iters):
    """The Python half of HinfRiccatiSolver.solve after :func:`riccati_warm`: validation or
    the reference solver, and the solver's ``stats``. Returns (P, K); raises RiccatiError."""
    from scara_drake.errors import RiccatiError
    from scara_drake.riccati import solve_hinf_riccati, validate_hinf_solution

    solver.stats["newton_iterations"] += int(iters)
    if status == RICCATI_VALIDATE:
        try:
            validate_hinf_solution(A, B, solver.Q, solver.R, solver.rho, solver.L, P,
                                   input_factor=solver.input_factor)
            status = RICCATI_ACCEPTED
        except RiccatiError:
            status = RICCATI_FALLBACK
    if status == RICCATI_ACCEPTED:
        solver.stats["newton"] += 1
        return P, K
    P = solve_hinf_riccati(A, B, solver.Q, solver.R, solver.rho, solver.L, method=solver.fallback,
                           input_factor=solver.input_factor)
    solver.stats["fallback"] += 1
    return P, solver.gain(B, P)


def riccati_solve(solver, A, B, P_guess=None, method=LYAP_AUTO):
    """HinfRiccatiSolver.solve(A, B, P_guess) with the warm-started path compiled: the same P
    (to ~1e-14), the same ``stats``; the eigenvalue validation and the reference solver stay
    in Python. Returns (P, K) with K = R^-1 B^T P; raises RiccatiError as ``solver.solve``."""
    if solver.warm_start and P_guess is not None and np.all(np.isfinite(P_guess)):
        P, K, status, iters = riccati_warm(A, B, solver.Rinv, solver.LLt_rho2, solver.Q, solver._Q_norm, P_guess,
                                           solver.newton_tol, solver.max_newton, method, solver.input_factor)
        return _riccati_decide(solver, A, B, P, K, status, iters)
    return _riccati_decide(solver, A, B, None, None, RICCATI_FALLBACK, 0)


# ============================================================================ controller
@njit(**_JIT)
def _reference_midpoint_into(x_ref, a_ref, a_prev, h, q, v, a):
    """The reference h ahead (HeldTorqueController.midpoint, h = Ts/2) into q, v, a (4 each):
    q_d + h v_d + h^2/2 a_ref, v_d + h a_ref, a_ref + (a_ref - a_prev) / 2."""
    hh = 0.5 * h * h
    for i in range(4):
        q[i] = x_ref[2 * i] + h * x_ref[2 * i + 1] + hh * a_ref[i]
        v[i] = x_ref[2 * i + 1] + h * a_ref[i]
        a[i] = a_ref[i] + 0.5 * (a_ref[i] - a_prev[i])


@njit(**_JIT)
def feedforward(x_ref, a_ref, a_prev, theta, g, Ts, midpoint):
    """NonlinearHinfController.feedforward: u_ref = M(q_d) q_d'' + C + G + d~ at the
    reference, extrapolated to t_k + Ts/2 when ``midpoint`` (a_prev: the last a_ref)."""
    q = np.empty(4)
    v = np.empty(4)
    a = np.empty(4)
    if midpoint:
        _reference_midpoint_into(x_ref, a_ref, a_prev, 0.5 * Ts, q, v, a)
    else:
        for i in range(4):
            q[i] = x_ref[2 * i]
            v[i] = x_ref[2 * i + 1]
            a[i] = a_ref[i]
    return inverse_dynamics(q, v, a, theta, g)


#: controller_config head: scheduled, operating point at u_ref, feedforward law, feedforward
#: at the midpoint, input factor, Newton tolerance, |Q|_F, max Newton steps, Lyapunov method,
#: warm start, g, Ts, counters; then theta_nominal (9), u_limit (4), R^-1 (16),
#: L L^T / rho^2 (64), Q (64)
_CTRL_HEAD = 13
#: the controller's memory (HeldTorqueController): a_prev (4), counters, K (4 x 8), P (8 x 8)
#: with the counters of NonlinearHinfController.COUNTERS
CTRL_COUNTERS = ("updates", "nonfinite_outputs", "saturated_updates", "riccati_failures", "rho_backoffs")
#: scratch: A (64), B (32), the Newton P (64), Newton iterations
CTRL_SCRATCH = 161
CONTROLLER_NONFINITE_STATE = 3


def controller_config(ctrl, method=None) -> np.ndarray:
    """The constants of a :class:`~scara_drake.systems.hinf_controller.NonlinearHinfController`
    (all states tracked, all inputs actuated) packed for :func:`controller_solve_inplace`."""
    s = ctrl.solver
    if s.Q.shape != (8, 8) or s.R.shape != (4, 4) or tuple(ctrl.COUNTERS) != CTRL_COUNTERS:
        raise ValueError("controller_config: all 8 states tracked and all 4 inputs actuated only")
    head = [float(ctrl.scheduled), float(ctrl.operating_point == "reference"), float(ctrl.law_name == "feedforward"),
            float(ctrl.feedforward_midpoint), s.input_factor, s.newton_tol, s._Q_norm, s.max_newton,
            LYAP_AUTO if method is None else method, float(s.warm_start), ctrl.model.params.g, ctrl.Ts,
            len(CTRL_COUNTERS)]
    parts = [np.array(head, float), ctrl.model.theta_params, ctrl.u_limit, s.Rinv, s.LLt_rho2, s.Q]
    return np.concatenate([np.asarray(p, float).ravel() for p in parts])


@njit(**_JIT)
def _ctrl_views(cfg, mem, scratch):
    o = _CTRL_HEAD + 13
    Rinv = cfg[o:o + 16].reshape((4, 4))
    LLt = cfg[o + 16:o + 80].reshape((8, 8))
    Q = cfg[o + 80:o + 144].reshape((8, 8))
    K = mem[9:41].reshape((4, 8))
    P = mem[41:105].reshape((8, 8))
    A = scratch[0:64].reshape((8, 8))
    B = scratch[64:96].reshape((8, 4))
    Pn = scratch[96:160].reshape((8, 8))
    return Rinv, LLt, Q, K, P, A, B, Pn


@njit(**_JIT)
def controller_solve_inplace(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, mem, scratch):
    """The first half of NonlinearHinfController._update (eq. 16-17, 82, 90): count the
    update, linearize at (x_hat, u_op) on the model at ``theta`` (u_op = u_ref, the reference's
    inverse dynamics, ERRATA E27, or u(t - Ts) + d_hat; B = E for the scheduled design) and
    solve the Riccati equation warm-started from the stored P (HinfRiccatiSolver.solve).

    ``u`` is the torque held until now, ``mem`` the controller's memory (updated in place:
    the updates counter, and K, P when the warm start is accepted). Returns RICCATI_ACCEPTED
    (0; then call :func:`controller_output_inplace`), RICCATI_VALIDATE (1) or
    RICCATI_FALLBACK (2): the Python decisions must give P (A, B and Newton's P are in
    ``scratch``); CONTROLLER_NONFINITE_STATE (3): x_hat is not finite, the last gain is kept
    and a Riccati failure counted."""
    Rinv, LLt, Q, K, P, A, B, Pn = _ctrl_views(cfg, mem, scratch)
    th = theta
    mem[4] += 1.0
    scratch[160] = 0.0
    if not np.all(np.isfinite(x_hat)):
        mem[7] += 1.0
        return CONTROLLER_NONFINITE_STATE
    u_op = np.empty(4)
    if cfg[1] != 0.0:
        q = np.empty(4)
        v = np.empty(4)
        for i in range(4):
            q[i] = x_ref[2 * i]
            v[i] = x_ref[2 * i + 1]
        t1, t2, t3, t4 = _inverse_dynamics4(q[1], v, a_ref, th, cfg[10])
        u_op[0], u_op[1], u_op[2], u_op[3] = t1, t2, t3, t4
    else:
        for i in range(4):
            u_op[i] = u[i] + d_hat[i]
    A[:, :] = 0.0
    B[:, :] = 0.0
    _jacobians_into(x_hat, u_op, _ZERO4, th, cfg[10], A, B)
    if cfg[0] != 0.0:  # scheduled R = M^-T M^-1: B R^-1 B^T = E E^T, the torque gain M K
        B[:, :] = 0.0
        B[1, 0] = B[3, 1] = B[5, 2] = B[7, 3] = 1.0
    if not (cfg[9] != 0.0 and np.any(P != 0.0) and np.all(np.isfinite(P))):
        return RICCATI_FALLBACK
    Pw, Kw, status, iters = riccati_warm(A, B, Rinv, LLt, Q, cfg[6], P, cfg[5], int(cfg[7]), int(cfg[8]), cfg[4])
    scratch[160] = iters
    Pn[:, :] = Pw
    if status == RICCATI_ACCEPTED:
        K[:, :] = Kw
        P[:, :] = Pw
    return status


@njit(**_JIT)
def controller_output_inplace(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem):
    """The second half of NonlinearHinfController._update with HeldTorqueController's guard:
    u = u_ref(midpoint) - M(q_hat) K e (scheduled; -K e otherwise; u_ref omitted for the
    printed law u = -K e, eq. 81), V = 1/2 e^T P e (eq. 85), then u - d_hat, a non-finite u
    replaced by the held one (or 0), clipped to u_limit, a non-finite V by the last one.
    ``u`` (in: the held torque; out: the new one), ``V`` (1) and ``mem`` (a_prev, counters,
    K, P) are updated in place."""
    th = theta
    K = mem[9:41].reshape((4, 8))
    P = mem[41:105].reshape((8, 8))
    u_lim = cfg[_CTRL_HEAD + 9:_CTRL_HEAD + 13]
    e = np.empty(8)
    for i in range(8):
        e[i] = x_hat[i] - x_ref[i]
    un = np.empty(4)
    if cfg[0] != 0.0:
        q = np.empty(4)
        for i in range(4):
            q[i] = x_hat[2 * i]
        M = mass_matrix(q, th)
        MK = np.empty((4, 8))
        _matmul_into(M, K, MK)
    else:
        MK = K.copy()
    for r in range(4):
        s = 0.0
        for j in range(8):
            s += MK[r, j] * e[j]
        un[r] = -s
    if cfg[2] != 0.0:
        first = mem[4] == 1.0  # no previous sample: a constant acceleration
        a_prev = a_ref if first else mem[0:4]
        ff = feedforward(x_ref, a_ref, a_prev, th, cfg[10], cfg[11], cfg[3] != 0.0)
        for r in range(4):
            un[r] += ff[r]
    Vn = 0.0
    for i in range(8):
        s = 0.0
        for j in range(8):
            s += (0.5 * e[j]) * P[j, i]
        Vn += s * e[i]
    for r in range(4):
        un[r] = un[r] - d_hat[r]
    _held_torque_guard(un, Vn, u_lim, a_ref, u, V, mem)


@njit(**_JIT)
def _held_torque_guard(un, Vn, u_lim, a_ref, u, V, mem):
    """The end of HeldTorqueController._update on the law's torque ``un`` (4, d_hat already
    taken off; overwritten) and V ``Vn``: a non-finite torque becomes the held one ``u`` (or
    zero) and is counted (mem[5]), the clamp to +-u_lim is counted (mem[6]), a non-finite V
    keeps the last; writes u, V and a_ref into mem[0:4] (the next update's a_prev)."""
    if not np.all(np.isfinite(un)):
        mem[5] += 1.0
        if np.all(np.isfinite(u)):
            un[:] = u
        else:
            un[:] = 0.0
    saturated = False
    for r in range(4):
        c = un[r]
        if c < -u_lim[r]:
            c = -u_lim[r]
        if c > u_lim[r]:
            c = u_lim[r]
        if c != un[r]:
            saturated = True
        u[r] = c
    if saturated:
        mem[6] += 1.0
    if not np.isfinite(Vn):
        Vn = V[0] if np.isfinite(V[0]) else 0.0
    V[0] = Vn
    for i in range(4):
        mem[i] = a_ref[i]


@njit(**_JIT)
def controller_step_inplace(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem, scratch):
    """:func:`controller_solve_inplace`, then :func:`controller_output_inplace` unless the
    Python decisions are needed (status 1 or 2: u, V and a_prev untouched)."""
    status = controller_solve_inplace(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, mem, scratch)
    if status == RICCATI_ACCEPTED or status == CONTROLLER_NONFINITE_STATE:
        controller_output_inplace(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem)
    return status


class ControllerKernel:
    """NonlinearHinfController's update (every state tracked, every input actuated) on the
    controller's own state arrays, in place: :func:`controller_step_inplace`, and for the
    periods the warm start does not settle the Python decisions of
    NonlinearHinfController._solve (validation, the scipy solver, the rho back-off), with
    ``solver.stats`` and the counters updated as the numpy path does."""

    def __init__(self, ctrl, method=None, hot=None):
        from scara_drake.compiled import hot_path

        self.ctrl = ctrl
        self.method = method
        self.scratch = np.zeros(CTRL_SCRATCH)
        hot = hot if hot is not None else hot_path()  # compiled ahead of time, else numba's
        self._step, self._output = hot.controller_step_inplace, hot.controller_output_inplace
        self.refresh()

    def refresh(self) -> None:
        """Pack the constants again (after the solver's weights were changed in place)."""
        s = self.ctrl.solver
        self.cfg = controller_config(self.ctrl, self.method)
        self.stats, self._llt, self._warm = s.stats, s.LLt_rho2, s.warm_start

    def step(self, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem) -> int:
        """Update u (4), V (1) and mem (the controller's memory) in place; returns the status
        of :func:`controller_solve_inplace`."""
        s = self.ctrl.solver
        if s.LLt_rho2 is not self._llt or s.warm_start != self._warm or s.stats is not self.stats:
            self.refresh()
        status = self._step(self.cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem, self.scratch)
        if status == RICCATI_ACCEPTED:
            self.stats["newton"] += 1
            self.stats["newton_iterations"] += int(self.scratch[160])
        elif status != CONTROLLER_NONFINITE_STATE:
            self._decide(status, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem)
        return status

    def _decide(self, status, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem):
        from scara_drake.riccati import RiccatiError, solve_hinf_riccati, validate_hinf_solution

        ctrl, s, sc = self.ctrl, self.ctrl.solver, self.scratch
        A, B = sc[0:64].reshape(8, 8).copy(), sc[64:96].reshape(8, 4).copy()
        self.stats["newton_iterations"] += int(sc[160])
        P = None
        if status == RICCATI_VALIDATE:
            P = sc[96:160].reshape(8, 8).copy()
            try:
                validate_hinf_solution(A, B, s.Q, s.R, s.rho, s.L, P, input_factor=s.input_factor)
                self.stats["newton"] += 1
            except RiccatiError:
                P = None
        if P is None:
            try:
                P = solve_hinf_riccati(A, B, s.Q, s.R, s.rho, s.L, method=s.fallback, input_factor=s.input_factor)
                self.stats["fallback"] += 1
            except RiccatiError:
                for solver in ctrl.backoff:
                    try:
                        P = solver.solve(A, B)
                        mem[8] += 1.0  # rho_backoffs
                        break
                    except RiccatiError:
                        continue
        if P is None:
            mem[7] += 1.0  # riccati_failures: the last gain is kept
        else:
            mem[9:41] = s.gain(B, P).ravel()
            mem[41:105] = P.ravel()
        self._output(self.cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem)


# ============================================================================ acceleration laws
#: the laws of :func:`acceleration_law_step`: computed torque (gains Kp, Kd) and the
#: flatness controller's two loops (gains K1, K2)
LAW_COMPUTED_TORQUE = 0.0
LAW_FLATNESS = 1.0
_ALAW_HEAD = 5  # kind, Ts, g, midpoint, counters


def acceleration_law_config(ctrl, law: str, gain1, gain2) -> np.ndarray:
    """The constants of a computed-torque (``law="computed_torque"``, gains Kp, Kd) or
    flatness controller (``"flatness"``, K1, K2), every input actuated, the three base
    counters, packed for :func:`acceleration_law_step`: [kind, Ts, g, midpoint, counters,
    theta (9), gain1 (4), gain2 (4), u_limit (4)]."""
    kind = {"computed_torque": LAW_COMPUTED_TORQUE, "flatness": LAW_FLATNESS}[law]
    head = [kind, ctrl.Ts, ctrl.model.params.g, float(ctrl.use_midpoint), len(ctrl.COUNTERS)]
    parts = [np.array(head, float), ctrl.model.theta_params, gain1, gain2, ctrl.u_limit]
    return np.concatenate([np.asarray(p, float).ravel() for p in parts])


@njit(**_JIT)
def acceleration_law_step(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem):
    """One update of HeldTorqueController._update for the laws u = inverse_dynamics(q, v, a)
    of ComputedTorqueController.control (a = a_ref - Kd e' - Kp e) and
    FlatnessController.control (eq. 114-115 corrected: a = z58_d' - K2 (v - z58_d),
    z58_d = v_d - K1 e, z58_d' = a_ref - K1 e'), with the same operations: from the second
    update on at the midpoint of the hold interval (HeldTorqueController.midpoint, the model
    at ``theta``), then u - d_hat, the non-finite guard, the clamp and the counters; in place
    on u (4), V (1) and mem ([a_prev (4), updates, nonfinite_outputs, saturated_updates])."""
    kind, Ts, g, midpoint = cfg[0], cfg[1], cfg[2], cfg[3]
    o = _ALAW_HEAD + 9
    g1, g2, lim = cfg[o:o + 4], cfg[o + 4:o + 8], cfg[o + 8:o + 12]
    mem[4] += 1.0
    q, v, qd, vd, a = np.empty(4), np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    for i in range(4):
        q[i], v[i], qd[i], vd[i], a[i] = x_hat[2 * i], x_hat[2 * i + 1], x_ref[2 * i], x_ref[2 * i + 1], a_ref[i]
    if midpoint != 0.0 and mem[4] != 1.0:
        h = 0.5 * Ts
        uf = np.empty(4)
        for i in range(4):
            uf[i] = u[i] + d_hat[i]
        a1, a2, a3, a4 = _qdd(x_hat, uf, _ZERO4, theta, g)
        acc = (a1, a2, a3, a4)
        for i in range(4):
            q[i] = x_hat[2 * i] + h * x_hat[2 * i + 1]
            v[i] = x_hat[2 * i + 1] + h * acc[i]
        _reference_midpoint_into(x_ref, a_ref, mem[0:4], h, qd, vd, a)
    cmd = np.empty(4)
    Vn = 0.0
    if kind == LAW_COMPUTED_TORQUE:
        for i in range(4):
            e, de = q[i] - qd[i], v[i] - vd[i]
            cmd[i] = a[i] - g2[i] * de - g1[i] * e
            Vn += de * de + e * (g1[i] * e)
    else:
        for i in range(4):
            e = q[i] - qd[i]
            z58_d = vd[i] - g1[i] * e
            e58 = v[i] - z58_d
            cmd[i] = (a[i] - g1[i] * (v[i] - vd[i])) - g2[i] * e58
            Vn += e * e + e58 * e58
    Vn *= 0.5
    t1, t2, t3, t4 = _inverse_dynamics4(q[1], v, cmd, theta, g)
    cmd[0], cmd[1], cmd[2], cmd[3] = t1 - d_hat[0], t2 - d_hat[1], t3 - d_hat[2], t4 - d_hat[3]
    _held_torque_guard(cmd, Vn, lim, a_ref, u, V, mem)


def warm_up() -> float:
    """Compile, or load from the on-disk cache, the hot-path kernels for the argument types the
    systems pass (the read-only state views of Drake's ``value()`` included): the filter with
    and without augmentation and the controller. Returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    from scara_drake.model import ScaraModel
    from scara_drake.systems.hinf_controller import NonlinearHinfController
    from scara_drake.systems.hinf_kalman_filter import HinfKalmanFilter

    model = ScaraModel()
    kf = HinfKalmanFilter(model, parameters=True, kernels=False)
    ro = np.zeros(kf_memory_size(kf.n))
    ro.flags.writeable = False
    kf_step_into(kf_config(kf), ro, np.zeros(4), np.zeros(4), np.zeros(kf_out_size(kf.n)))
    ctrl = NonlinearHinfController(model, kernels=False)
    k = ControllerKernel(ctrl)
    z4, z8 = np.zeros(4), np.zeros(8)
    k.step(z8, z8, z4, model.theta_params.copy(), z4, np.zeros(4), np.zeros(1), np.zeros(105))
    from scara_drake.systems.baselines import ComputedTorqueController

    ct = ComputedTorqueController(model, kernels=False)
    acceleration_law_step(acceleration_law_config(ct, "computed_torque", ct.Kp, ct.Kd), z8, z8, z4,
                          model.theta_params.copy(), z4, np.zeros(4), np.zeros(1), np.zeros(7))
    return time.perf_counter() - t0
