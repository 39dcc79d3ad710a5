"""The H-infinity Riccati equation (eq. 82/90) solved warm, every sampling period.

    A^T P + P A + Q - P S P = 0,   S = c B R^-1 B^T - L L^T / rho^2,   K = R^-1 B^T P

The controller relinearizes every Ts (eq. 16-17) and the solution moves little from one
period to the next, so each period starts Newton-Kleinman from the last P: usually one
step, each a Lyapunov equation, solved per component of the coupling graph (the quill
decouples) by its symmetric Kronecker system (Gaussian elimination, no LAPACK call). A
solution is accepted only with a certificate (:func:`certified`);
:class:`scara_drake.control.riccati.HinfRiccatiSolver` validates the rest and falls back to the
reference solver (scipy, :mod:`scara_drake.control.riccati`), which is also the oracle of
tests/test_riccati.py. Kernels (:mod:`scara_drake.base.jit`): no Python
objects, float64 arrays in and out.
"""

import numpy as np

from scara_drake.base.jit import njit
from scara_drake.kernels.dynamics import all_finite, cholesky_into, lu_solve_into, mm, mm_into, symmetrize_into

#: riccati_warm's verdicts
ACCEPTED, VALIDATE, FALLBACK = 0, 1, 2


@njit
def quadratic_term(B, Rinv, LLt_rho2, factor):
    """S = c B R^-1 B^T - L L^T / rho^2 (the bracket of eq. 82/90)."""
    S = mm(mm(B, Rinv), B.T)
    for i in range(S.shape[0]):
        for j in range(S.shape[1]):
            S[i, j] = factor * S[i, j] - LLt_rho2[i, j]
    return S


@njit
def _root(label, i):
    while label[i] != i:
        i = label[i]
    return i


@njit
def components(A, S, Q):
    """(label (n,), count): the connected components of the coupling graph of (A, S, Q), i ~ j
    when any of A, S, Q couples them (NaN counts), labelled in order of their smallest index.
    A^T P + P A + Q - P S P = 0 then splits into one equation per component and the
    stabilizing P is zero between them; the SCARA's quill decouples (8 = 6 + 2 states).
    One pass over the pairs, joining each pair's trees under the smaller root (union-find)."""
    n = A.shape[0]
    root = np.arange(n)
    for i in range(n):
        for j in range(i + 1, n):
            if A[i, j] != 0.0 or S[i, j] != 0.0 or Q[i, j] != 0.0 or A[j, i] != 0.0 or S[j, i] != 0.0 \
                    or Q[j, i] != 0.0:
                a, b = _root(root, i), _root(root, j)
                if a < b:
                    root[b] = a
                elif b < a:
                    root[a] = b
    count = 0
    out = np.empty(n, np.int64)
    for i in range(n):
        r = _root(root, i)
        if r == i:
            out[i] = count
            count += 1
        else:
            out[i] = out[r]  # r < i: labelled already
    return out, count


@njit
def _lyapunov_into(F, C, X, idx):
    """X[idx, idx] = Y, Y = Y^T with F_b^T Y + Y F_b = C_b on the rows and columns ``idx`` of
    F and C: the symmetric Kronecker system of its nb (nb + 1) / 2 unknowns, solved by
    Gaussian elimination (:func:`scara_drake.kernels.dynamics.lu_solve_into`, without LAPACK's call
    overhead). False on a singular system (F_b has eigenvalues lambda_i + lambda_j = 0)."""
    nb = idx.shape[0]
    m = nb * (nb + 1) // 2
    index = np.empty((nb, nb), np.int64)
    r = 0
    for i in range(nb):
        for j in range(i, nb):
            index[i, j] = index[j, i] = r
            r += 1
    K = np.zeros((m, m))
    rhs = np.empty((m, 1))
    for i in range(nb):
        for j in range(i, nb):
            row = index[i, j]
            rhs[row, 0] = C[idx[i], idx[j]]
            for k in range(nb):  # (F^T X)_ij = sum_k F_ki X_kj, (X F)_ij = sum_k X_ik F_kj
                K[row, index[k, j]] += F[idx[k], idx[i]]
                K[row, index[i, k]] += F[idx[k], idx[j]]
    if not lu_solve_into(K, rhs):
        return False
    for i in range(nb):
        for j in range(nb):
            X[idx[i], idx[j]] = rhs[index[i, j], 0]
    return True


@njit
def lyapunov(F, C):
    """X = X^T with F^T X + X F = C (C symmetric), by :func:`_lyapunov_into`. Raises on a
    singular system."""
    X = np.empty_like(F)
    if not _lyapunov_into(F, C, X, np.arange(F.shape[0])):
        raise ValueError("singular Lyapunov equation")
    return X


@njit
def _frobenius(M):
    s = 0.0
    for v in M.ravel():
        s += v * v
    return np.sqrt(s)


@njit
def newton_kleinman(A, S, Q, Q_norm, P0, tol, max_iter):
    """Newton-Kleinman from P0, at least one step, each (A - S P)^T P' + P' (A - S P) =
    -Q - P S P, per component of (A, S, Q), until the Frobenius residual is <= tol (2 |A^T P|_F
    + |Q|_F + |P S P|_F). Returns (P, converged, iterations, ok): ok False where a Lyapunov
    equation is singular."""
    n = A.shape[0]
    label, count = components(A, S, Q)
    P = P0.copy()
    for i in range(n):
        for j in range(n):
            if label[i] != label[j]:
                P[i, j] = 0.0  # rounding noise of whatever solved it last
    start, order = np.zeros(count + 1, np.int64), np.empty(n, np.int64)  # the components' indices
    for b in range(count):
        k = start[b]
        for i in range(n):
            if label[i] == b:
                order[k] = i
                k += 1
        start[b + 1] = k
    X, C, F, T, PSP, AtP = (np.zeros((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n)),
                            np.empty((n, n)), np.empty((n, n)))  # the iterations' matrices, reused
    mm_into(P, S, T)
    mm_into(T, P, PSP)
    for it in range(max_iter):
        mm_into(S, P, F)
        for i in range(n):
            for j in range(n):
                F[i, j] = A[i, j] - F[i, j]  # F = A - S P
                C[i, j] = -Q[i, j] - PSP[i, j]
        for b in range(count):
            if not _lyapunov_into(F, C, X, order[start[b]:start[b + 1]]):
                return P, False, it, False
        symmetrize_into(X, P)
        mm_into(P, S, T)
        mm_into(T, P, PSP)
        mm_into(A.T, P, AtP)
        r = 0.0
        for i in range(n):
            for j in range(n):
                v = AtP[i, j] + AtP[j, i] + Q[i, j] - PSP[i, j]
                r += v * v
        if np.sqrt(r) <= tol * (2.0 * _frobenius(AtP) + Q_norm + _frobenius(PSP)):
            return P, True, it + 1, True
    return P, False, max_iter, True


@njit
def _positive_definite(M):
    """The Cholesky factorization of (M + M^T) / 2 exists."""
    n = M.shape[0]
    Ms, L = np.empty((n, n)), np.empty((n, n))
    symmetrize_into(M, Ms)
    return cholesky_into(Ms, L)


@njit
def certified(A, B, K, P):
    """P > 0 and W = -((A - B K)^T P + P (A - B K)) > 0 (Cholesky), K = R^-1 B^T P: then
    A - B K is Hurwitz (Lyapunov), and so is A - 2 B K, whose W is larger by 2 P B R^-1 B^T P."""
    if not _positive_definite(P):
        return False
    Acl = mm(B, K)
    for i in range(Acl.shape[0]):
        for j in range(Acl.shape[1]):
            Acl[i, j] = A[i, j] - Acl[i, j]
    AclP = mm(Acl.T, P)
    for i in range(AclP.shape[0]):  # W = -(AclP + AclP^T), in place
        for j in range(i, AclP.shape[1]):
            AclP[i, j] = AclP[j, i] = -(AclP[i, j] + AclP[j, i])
    return _positive_definite(AclP)


@njit
def riccati_warm(A, B, Rinv, LLt_rho2, Q, P_guess, settings, P, K):
    """The warm-started solve of eq. (82)/(90) from ``P_guess`` into P (n, n) and K = R^-1 B^T P
    (m, n). ``settings`` = [|Q|_F, tolerance, max Newton steps, input factor c, iterations
    (written back)]. Returns ACCEPTED (Newton converged, P finite, certified, within 10 % of
    P_guess), VALIDATE (converged and certified, but farther: accept only after
    :func:`validate_hinf_solution`) or FALLBACK (the reference solver must decide)."""
    S = quadratic_term(B, Rinv, LLt_rho2, settings[3])
    Pn, converged, iterations, ok = newton_kleinman(A, S, Q, settings[0], P_guess, settings[1], int(settings[2]))
    settings[4] = iterations
    P[:, :] = Pn
    K[:, :] = mm(Rinv, mm(B.T, Pn))
    if not (ok and converged and all_finite(Pn)) or not certified(A, B, K, Pn):
        return FALLBACK
    change, size = 0.0, 0.0
    for i in range(Pn.shape[0]):
        for j in range(Pn.shape[1]):
            change, size = max(change, abs(Pn[i, j] - P_guess[i, j])), max(size, abs(Pn[i, j]))
    return ACCEPTED if change <= 0.1 * size else VALIDATE
