"""The SCARA dynamics of sections 2-3 (eq. 1-17), corrected: the package's one implementation.

Every model evaluation of the package, per sample or offline, runs these functions: the
filter's and the controllers' kernels call them directly, :class:`scara_drake.robot.model.ScaraModel`
through the ``*_many`` loops at the end. They are compiled by numba (:mod:`scara_drake.base.jit`;
ahead of time by :mod:`scara_drake.kernels.compiled`); Drake's MultibodyPlant is their test oracle
(tests/test_model.py, tests/test_errata.py), the printed equations that disagree with it are
in docs/ERRATA.md.

Notation. q, v, a (4): positions, velocities, accelerations of theta1..theta4; x (8): the
paper's state [q1, v1, q2, v2, q3, v3, q4, v4] (eq. 11); theta (9) = (p1..p5, b1..b4): the
lumped inertias of eq. (2)-(3) and the viscous friction, in which the dynamics are linear;
g: gravity. With c2 = cos q2, s2 = sin q2 (ERRATA E1-E7):

    M = [[p1 + p2 c2, p3 + p2 c2 / 2, 0, -p5], [p3 + p2 c2 / 2, p3, 0, -p5],
         [0, 0, p4, 0], [-p5, -p5, 0, p5]]                                    (eq. 2)
    C = [-p2 s2 (v1 v2 + v2^2 / 2), p2 s2 v1^2 / 2, 0, 0],  G = [0, 0, p4 g, 0],
    d~ = b v                                                                   (eq. 3, 6)
    M a + C + G + d~ = tau                                                     (eq. 1)

The quill decouples (m13 = m23 = m34 = 0), so M^-1 is the cofactors of the (q1, q2, q4)
block over its determinant (eq. 4) and 1/p4.
"""

from __future__ import annotations

import math

import numpy as np

from scara_drake.base.jit import njit

N_THETA = 9


# ----------------------------------------------------------------------- eq. (2)-(4)
@njit
def mass_entries(c2, th):
    """(m11, m12): the entries of M that move with q2, at cos q2 = c2 (eq. 2 corrected,
    ERRATA E2, E3); the rest of M is constant (m22 = p3, m33 = p4, m44 = p5, m14 = m24 = -p5)."""
    return th[0] + th[1] * c2, th[2] + 0.5 * th[1] * c2


@njit
def minv_block(c2, th):
    """(i11, i12, i14, i22, i24, i44): M^-1 of the (q1, q2, q4) block at cos q2 = c2, by
    cofactors over the determinant (eq. 4, corrected: ERRATA E6)."""
    p3, p5 = th[2], th[4]
    a, b = mass_entries(c2, th)
    co11 = p3 * p5 - p5 * p5
    co12 = -(b * p5 - p5 * p5)
    co13 = -b * p5 + p3 * p5
    inv_det = 1.0 / (a * co11 + b * co12 - p5 * co13)
    return (co11 * inv_det, co12 * inv_det, co13 * inv_det,
            (a * p5 - p5 * p5) * inv_det, (a * p5 - b * p5) * inv_det, (a * p3 - b * b) * inv_det)


@njit
def mass_matrix(q, th):
    """M(q) (4, 4), eq. (2) corrected (ERRATA E2, E3: m21, m22 use p3)."""
    p3, p4, p5 = th[2], th[3], th[4]
    M = np.zeros((4, 4))
    M[0, 0], M[0, 1] = mass_entries(math.cos(q[1]), th)
    M[1, 0] = M[0, 1]
    M[1, 1] = p3
    M[2, 2] = p4
    M[0, 3] = M[3, 0] = M[1, 3] = M[3, 1] = -p5
    M[3, 3] = p5
    return M


@njit
def mass_matrix_inverse(q, th):
    """M(q)^-1 (4, 4), eq. (4) corrected (ERRATA E6)."""
    return _minv4(math.cos(q[1]), th)


@njit
def _minv4(c2, th):
    i11, i12, i14, i22, i24, i44 = minv_block(c2, th)
    Mi = np.zeros((4, 4))
    Mi[0, 0], Mi[0, 1], Mi[0, 3] = i11, i12, i14
    Mi[1, 0], Mi[1, 1], Mi[1, 3] = i12, i22, i24
    Mi[3, 0], Mi[3, 1], Mi[3, 3] = i14, i24, i44
    Mi[2, 2] = 1.0 / th[3]
    return Mi


# ----------------------------------------------------------------------- eq. (1), (3), (8)
@njit
def bias_entries(q2, v, th, g):
    """(h1, h2, h3, h4) = C(q, v) + G + d~(v) at q2 and the velocities v (4): everything in
    eq. (1) but M a and tau (ERRATA E4, E5), by element (the one formula of :func:`bias`,
    :func:`inverse_dynamics_into` and :func:`accelerations_into`)."""
    p2, s2 = th[1], math.sin(q2)
    return (-p2 * s2 * (v[0] * v[1] + 0.5 * v[1] * v[1]) + th[5] * v[0],
            0.5 * p2 * s2 * v[0] * v[0] + th[6] * v[1],
            th[3] * g + th[7] * v[2],
            th[8] * v[3])


@njit
def bias(q, v, th, g):
    """h = C(q, v) + G + d~(v) (4): :func:`bias_entries`."""
    h = np.empty(4)
    h[0], h[1], h[2], h[3] = bias_entries(q[1], v, th, g)
    return h


@njit
def inverse_dynamics_into(q, v, a, th, g, tau):
    """tau = M(q) a + C(q, v) + G + d~(v) (4), eq. (1) solved for the torque, into ``tau``
    (which may be ``a``): :func:`bias_entries` plus the rows of :func:`mass_matrix` by element,
    its zeros skipped (the same sums: a zero term adds exactly 0), no temporary."""
    p3, p4, p5 = th[2], th[3], th[4]
    m11, m12 = mass_entries(math.cos(q[1]), th)
    h1, h2, h3, h4 = bias_entries(q[1], v, th, g)
    a1, a2, a3, a4 = a[0], a[1], a[2], a[3]
    tau[0] = h1 + ((m11 * a1 + m12 * a2) + -p5 * a4)
    tau[1] = h2 + ((m12 * a1 + p3 * a2) + -p5 * a4)
    tau[2] = h3 + p4 * a3
    tau[3] = h4 + ((-p5 * a1 + -p5 * a2) + p5 * a4)


@njit
def inverse_dynamics(q, v, a, th, g):
    """tau = M(q) a + C(q, v) + G + d~(v) (4), eq. (1) solved for the torque."""
    tau = np.empty(4)
    inverse_dynamics_into(q, v, a, th, g, tau)
    return tau


@njit
def accelerations_into(q2, v, force, th, g, a):
    """q'' = M^-1 (force - h) (4) into ``a`` at q2 and the velocities v (4), eq. (8); ``force``
    is the generalized force the joints feel (the torque plus any disturbance). By element:
    no temporaries, and M^-1's zeros skipped."""
    i11, i12, i14, i22, i24, i44 = minv_block(math.cos(q2), th)
    h1, h2, h3, h4 = bias_entries(q2, v, th, g)
    r1, r2, r4 = force[0] - h1, force[1] - h2, force[3] - h4
    a[0] = i11 * r1 + i12 * r2 + i14 * r4
    a[1] = i12 * r1 + i22 * r2 + i24 * r4
    a[2] = (1.0 / th[3]) * (force[2] - h3)
    a[3] = i14 * r1 + i24 * r2 + i44 * r4


@njit
def accelerations(x, force, th, g):
    """q'' = M^-1 (force - h) (4) at the state x (8, the paper's order), eq. (8)."""
    a = np.empty(4)
    accelerations_into(x[2], x[1::2], force, th, g, a)
    return a


@njit
def xdot_into(x, force, th, g, out):
    """x' = f(x) + g(x) force (8) into ``out``, eq. (12)-(13): the velocities, then the
    accelerations (:func:`accelerations_into` into out's odd entries)."""
    for i in range(4):
        out[2 * i] = x[2 * i + 1]
    accelerations_into(x[2], x[1::2], force, th, g, out[1::2])


@njit
def xdot(x, force, th, g):
    """x' = f(x) + g(x) force (8), eq. (12)-(13)."""
    out = np.empty(8)
    xdot_into(x, force, th, g, out)
    return out


@njit
def rk4_step(x, force, th, g, h):
    """x after one classical Runge-Kutta step of length h of eq. (13), ``force`` held (the
    stages in one scratch array: the filter runs it every sample)."""
    k = np.empty((5, 8))  # k1..k4, then the stages' state
    xt, out = k[4], np.empty(8)
    xdot_into(x, force, th, g, k[0])
    for i in range(8):
        xt[i] = x[i] + 0.5 * h * k[0, i]
    xdot_into(xt, force, th, g, k[1])
    for i in range(8):
        xt[i] = x[i] + 0.5 * h * k[1, i]
    xdot_into(xt, force, th, g, k[2])
    for i in range(8):
        xt[i] = x[i] + h * k[2, i]
    xdot_into(xt, force, th, g, k[3])
    for i in range(8):
        out[i] = x[i] + (h / 6.0) * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
    return out


# ----------------------------------------------------------------------- eq. (16)-(70)
@njit
def jacobians_into(x, force, th, g, A, B):
    """A (8, 8) = d/dx [f + g force] and B (8, 4) = g(x) at (x, force), eq. (16)-(17), into
    A and B (views of a larger matrix allowed), whose zeros they must already hold.

    Only q2 enters M and only q2 and the velocities enter C, so with q'' = M^-1 (force - h):

        d q''/d q2 = -M^-1 (dM/dq2 q'' + dh/dq2),   d q''/d v = -M^-1 dh/dv

    the quotient rule of eq. (21)-(32) on cofactors over det M (eq. 33-49), written with
    d(M^-1) = -M^-1 (dM) M^-1; the element derivatives are the corrected ones (ERRATA E8-E12)."""
    q2, v1, v2 = x[2], x[1], x[3]
    p2, s2, c2 = th[1], math.sin(q2), math.cos(q2)
    Mi = _minv4(c2, th)
    w = np.zeros((5, 4))  # q'' (row 0), then dh/dv
    a, dh_dv = w[0], w[1:]
    accelerations_into(q2, x[1::2], force, th, g, a)
    cv = v1 * v2 + 0.5 * v2 * v2
    w0 = -p2 * s2 * (a[0] + 0.5 * a[1]) - p2 * c2 * cv  # dM/dq2 q'' + dh/dq2 (rows 1, 2; 0 below)
    w1 = -0.5 * p2 * s2 * a[0] + 0.5 * p2 * c2 * v1 * v1
    dh_dv[0, 0] = -p2 * s2 * v2
    dh_dv[0, 1] = -p2 * s2 * (v1 + v2)
    dh_dv[1, 0] = p2 * s2 * v1
    for i in range(4):
        dh_dv[i, i] += th[5 + i]
    for i in range(4):  # d q''/d q2 = -M^-1 w, d q''/d v = -M^-1 dh/dv
        A[2 * i, 2 * i + 1] = 1.0
        A[2 * i + 1, 2] = -(Mi[i, 0] * w0 + Mi[i, 1] * w1)
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += Mi[i, k] * dh_dv[k, j]
            A[2 * i + 1, 2 * j + 1] = -s
            B[2 * i + 1, j] = Mi[i, j]


@njit
def jacobians(x, force, th, g):
    """(A (8, 8), B (8, 4)) = (d/dx [f + g force], g(x)) at (x, force): :func:`jacobians_into`."""
    A, B = np.zeros((8, 8)), np.zeros((8, 4))
    jacobians_into(x, force, th, g, A, B)
    return A, B


@njit
def regressor(q, v, a, g):
    """Y (4, 9) with Y theta = M(q) a + C(q, v) + G + d~(v): eq. (1)-(3) written linear in
    theta = (p1..p5, b1..b4)."""
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    Y = np.zeros((4, N_THETA))
    Y[0, 0] = a[0]
    Y[0, 1] = c2 * a[0] + 0.5 * c2 * a[1] - s2 * (v[0] * v[1] + 0.5 * v[1] * v[1])
    Y[0, 2] = a[1]
    Y[0, 4] = -a[3]
    Y[0, 5] = v[0]
    Y[1, 1] = 0.5 * c2 * a[0] + 0.5 * s2 * v[0] * v[0]
    Y[1, 2] = a[0] + a[1]
    Y[1, 4] = -a[3]
    Y[1, 6] = v[1]
    Y[2, 3] = a[2] + g
    Y[2, 7] = v[2]
    Y[3, 4] = a[3] - a[0] - a[1]
    Y[3, 8] = v[3]
    return Y


@njit
def accelerations_theta_jacobian(x, force, th, g):
    """d q''/d theta (4, 9) = -M^-1 Y(q, v, q''): M q'' + h = force differentiated at fixed
    force (the filter's parameter columns)."""
    Mi = _minv4(math.cos(x[2]), th)
    Y = regressor(x[0::2], x[1::2], accelerations(x, force, th, g), g)
    J = np.empty((4, N_THETA))
    for i in range(4):
        for k in range(N_THETA):
            J[i, k] = -(Mi[i, 0] * Y[0, k] + Mi[i, 1] * Y[1, k] + Mi[i, 2] * Y[2, k] + Mi[i, 3] * Y[3, k])
    return J


@njit
def cholesky_into(M, L):
    """L L^T = M (lower triangle of M read, L's upper left as it was) by Cholesky, in place of
    numpy.linalg.cholesky (no LAPACK call, no allocation): False where M is not positive
    definite or not finite (numpy's LinAlgError)."""
    n = M.shape[0]
    if not all_finite(M):
        return False
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    return True


@njit
def mm_into(A, B, C):
    """C = A @ B into C (not A or B) for the kernels' small matrices (up to ~8 x 8 twice as
    fast as numba's BLAS call, which allocates and dispatches; any layout, transposed views
    included)."""
    C[:, :] = 0.0
    for i in range(A.shape[0]):
        for k in range(A.shape[1]):
            a = A[i, k]
            if a != 0.0:  # the Jacobians' and the gains' zeros
                for j in range(B.shape[1]):
                    C[i, j] += a * B[k, j]


@njit
def mm(A, B):
    """A @ B (a new matrix): :func:`mm_into`."""
    C = np.empty((A.shape[0], B.shape[1]))
    mm_into(A, B, C)
    return C


@njit
def all_finite(A):
    """np.all(np.isfinite(A)) for a matrix, without the temporary."""
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            if not np.isfinite(A[i, j]):
                return False
    return True


@njit
def symmetrize_into(M, out):
    """out = (M + M^T) / 2 (``out`` may be ``M``: each pair is read before it is written)."""
    n = M.shape[0]
    for i in range(n):
        out[i, i] = M[i, i]
        for j in range(i + 1, n):
            out[i, j] = out[j, i] = 0.5 * (M[i, j] + M[j, i])


@njit
def lu_solve_into(A, B):
    """X with A X = B, in place (A becomes its LU factors, B the solution), by Gaussian
    elimination with partial pivoting as LAPACK's getrf/getrs, without numba's call overhead
    (~1.5 us for an 8 x 8 system: copies, checks, Fortran order). False where a pivot is
    exactly 0 or an entry not finite (numpy's LinAlgError)."""
    n, k = A.shape[0], B.shape[1]
    if not (all_finite(A) and all_finite(B)):
        return False
    for j in range(n):
        p = j
        for i in range(j + 1, n):
            if abs(A[i, j]) > abs(A[p, j]):
                p = i
        if A[p, j] == 0.0:
            return False
        if p != j:
            for c in range(n):
                A[j, c], A[p, c] = A[p, c], A[j, c]
            for c in range(k):
                B[j, c], B[p, c] = B[p, c], B[j, c]
        inv = 1.0 / A[j, j]
        for i in range(j + 1, n):
            f = A[i, j] * inv
            A[i, j] = f
            if f != 0.0:  # the Kronecker systems are sparse
                for c in range(j + 1, n):
                    A[i, c] -= f * A[j, c]
                for c in range(k):
                    B[i, c] -= f * B[j, c]
    for j in range(n - 1, -1, -1):  # row by row (contiguous), each sum in the order of i
        for i in range(j + 1, n):
            a = A[j, i]
            for c in range(k):
                B[j, c] -= a * B[i, c]
        inv = 1.0 / A[j, j]
        for c in range(k):
            B[j, c] *= inv
    return True


@njit
def plausible(th):
    """p1..p5 > 0, b >= 0 and M positive definite at every q2 (the (q1, q2, q4) block at
    cos q2 = -1 and +1, where it is extreme, by Cholesky). A NaN is not caught here."""
    for i in range(5):
        if th[i] <= 0.0:
            return False
    for i in range(5, 9):
        if th[i] < 0.0:
            return False
    p3, p5 = th[2], th[4]
    M, L = np.empty((3, 3)), np.empty((3, 3))
    for c2 in (-1.0, 1.0):
        M[0, 0], M[1, 0] = mass_entries(c2, th)
        M[1, 1], M[2, 0], M[2, 1], M[2, 2] = p3, -p5, -p5, p5
        if not cholesky_into(M, L):
            return False
    return True


# ----------------------------------------------------------------------- many states
# ScaraModel's entry points: row k of each input is one state; the results go into ``out``.
@njit
def mass_matrix_many(q, th, out):
    for k in range(q.shape[0]):
        out[k] = mass_matrix(q[k], th)


@njit
def mass_matrix_inverse_many(q, th, out):
    for k in range(q.shape[0]):
        out[k] = mass_matrix_inverse(q[k], th)


@njit
def bias_many(q, v, th, g, out):
    for k in range(q.shape[0]):
        out[k] = bias(q[k], v[k], th, g)


@njit
def inverse_dynamics_many(q, v, a, th, g, out):
    for k in range(q.shape[0]):
        out[k] = inverse_dynamics(q[k], v[k], a[k], th, g)


@njit
def xdot_many(x, force, th, g, out):
    for k in range(x.shape[0]):
        out[k] = xdot(x[k], force[k], th, g)


@njit
def jacobians_many(x, force, th, g, A, B):
    for k in range(x.shape[0]):
        A[k], B[k] = jacobians(x[k], force[k], th, g)


@njit
def regressor_many(q, v, a, g, out):
    for k in range(q.shape[0]):
        out[k] = regressor(q[k], v[k], a[k], g)


@njit
def plausible_many(th, out):
    for k in range(th.shape[0]):
        out[k] = 1.0 if plausible(th[k]) else 0.0
