"""docs/ERRATA.md, tested: the printed model and Jacobians of Rigatos et al. (2023), eq. (1)-(70),
against Drake's MultibodyPlant built from scara_drake/models/scara.urdf.

For each entry E<n> the test evaluates the printed form (tests/paper_printed.py), asserts that
it disagrees with Drake -- or, where the error is multiplied by a zero of this robot's
inertia matrix, that it disagrees with the exact minor/derivative of a generic matrix and
agrees with Drake here -- and that the corrected form agrees with Drake to ~1e-12.

Run ``python tests/test_errata.py`` to print the measured numbers quoted in docs/ERRATA.md.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.systems.framework import OutputPortSelection
from pydrake.systems.primitives import FirstOrderTaylorApproximation

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_printed as pp  # noqa: E402

from scara_drake.base.state import DRAKE_INDEX_OF_PAPER, drake_from_paper, paper_from_drake, split  # noqa: E402
from scara_drake.robot.crosscheck import DrakeReference, random_states  # noqa: E402
from scara_drake.robot.model import ScaraModel  # noqa: E402
from scara_drake.robot.parameters import ScaraParameters  # noqa: E402

N_STATES = 20
SEED = 2023
#: agreement of a corrected form with Drake (relative, max-norm per state)
TIGHT = 1e-12
#: an error "invisible for this robot" must vanish to rounding (relative)
INVISIBLE = 1e-13
#: an error counts as "visible" / "wrong in general" above this relative size
VISIBLE = 1e-8

ALL_IJ = [10 * i + j for i in range(1, 5) for j in range(1, 5)]


# ============================================================================ helpers
def rel_err(ours, theirs) -> float:
    """max |ours - theirs| / max |theirs|, the scale taken per sample (leading axis)."""
    ours, theirs = np.asarray(ours, float), np.asarray(theirs, float)
    if theirs.ndim == 0 or ours.shape != theirs.shape:
        ours, theirs = np.broadcast_arrays(ours, theirs)
    if theirs.ndim < 2:
        theirs, ours = theirs[None], ours[None]
    axes = tuple(range(1, theirs.ndim))
    scale = np.maximum(np.abs(theirs).max(axis=axes, keepdims=True), 1e-300)
    return float((np.abs(ours - theirs) / scale).max())


def submatrix(m, i, j):
    """m without row i and column j (1-based)."""
    rows = [r for r in range(4) if r != i - 1]
    cols = [c for c in range(4) if c != j - 1]
    return m[..., rows, :][..., :, cols]


def true_minors(m) -> np.ndarray:
    """M_ij = det of m without row i and column j."""
    m = np.asarray(m, float)
    out = np.zeros(m.shape)
    for ij in ALL_IJ:
        i, j = divmod(ij, 10)
        out[..., i - 1, j - 1] = np.linalg.det(submatrix(m, i, j))
    return out


def true_dminors(m, dm) -> np.ndarray:
    """Exact derivative of M_ij along dm: by multilinearity, the sum over the three columns
    of the 3x3 minor of the determinant with that column replaced by its derivative."""
    m, dm = np.asarray(m, float), np.asarray(dm, float)
    out = np.zeros(np.broadcast_shapes(m.shape, dm.shape))
    for ij in ALL_IJ:
        i, j = divmod(ij, 10)
        s, ds = submatrix(m, i, j), submatrix(dm, i, j)
        total = 0.0
        for k in range(3):
            sk = np.array(s, copy=True)
            sk[..., :, k] = ds[..., :, k]
            total = total + np.linalg.det(sk)
        out[..., i - 1, j - 1] = total
    return out


def _det2(a, r, c):
    return a[..., r[0], c[0]] * a[..., r[1], c[1]] - a[..., r[0], c[1]] * a[..., r[1], c[0]]


def _ddet2(a, d, r, c):
    return (d[..., r[0], c[0]] * a[..., r[1], c[1]] + a[..., r[0], c[0]] * d[..., r[1], c[1]]
            - d[..., r[0], c[1]] * a[..., r[1], c[0]] - a[..., r[0], c[1]] * d[..., r[1], c[0]])


def correct_dcofactor_lines(m, dm, ij):
    """The six lines the printed dM_ij should have: the product rule on the expansion of the
    minor along its first row, (-1)^k [dm_{r,c_k} det2_k  +  m_{r,c_k} d det2_k], k = 0, 1, 2."""
    i, j = divmod(ij, 10)
    rows = [r for r in range(4) if r != i - 1]
    cols = [c for c in range(4) if c != j - 1]
    out = []
    for k in range(3):
        rest = [cols[x] for x in range(3) if x != k]
        s = (-1) ** k
        out += [s * dm[..., rows[0], cols[k]] * _det2(m, rows[1:], rest),
                s * m[..., rows[0], cols[k]] * _ddet2(m, dm, rows[1:], rest)]
    return out


def wrong_lines(m, dm, tol=VISIBLE) -> dict:
    """{ij: [printed line numbers of eq. (33)-(48) that differ from the correct line]}."""
    printed = pp.dcofactor_lines_eq33_48(m, dm)
    scale = np.abs(true_dminors(m, dm)).max(axis=(-2, -1)) + np.abs(true_minors(m)).max(axis=(-2, -1))
    out = {}
    for ij in ALL_IJ:
        correct = correct_dcofactor_lines(m, dm, ij)
        out[ij] = [k + 1 for k in range(6) if np.max(np.abs(printed[ij][k] - correct[k]) / scale) > tol]
    return out


def adjugate(cof) -> np.ndarray:
    """adj_ij = (-1)^(i+j) M_ji."""
    signs = np.array([[(-1) ** (i + j) for j in range(4)] for i in range(4)])
    return signs * np.swapaxes(cof, -1, -2)


def exact_ddet(cof, dm) -> np.ndarray:
    """d det M = sum_ij (-1)^(i+j) M_ij dm_ij."""
    signs = np.array([[(-1) ** (i + j) for j in range(4)] for i in range(4)])
    return np.einsum("ij,...ij,...ij->...", signs, cof, dm)


def wrong_set(printed, truth, tol=VISIBLE) -> set:
    """Element names ij where printed differs from truth by more than tol (relative to the
    largest |truth| entry of that sample)."""
    printed, truth = np.asarray(printed), np.asarray(truth)
    scale = np.abs(truth).max(axis=(-2, -1), keepdims=True)
    err = (np.abs(printed - truth) / scale).reshape((-1, 4, 4)).max(axis=0)
    return {10 * (i + 1) + (j + 1) for i in range(4) for j in range(4) if err[i, j] > tol}


def generic_matrices(n=8, seed=5, symmetric=False):
    """Random dense 4x4 matrices m and directions dm (no zero entries)."""
    rng = np.random.default_rng(seed)
    m = rng.uniform(0.5, 2.0, (n, 4, 4)) * rng.choice([-1, 1], (n, 4, 4))
    dm = rng.uniform(0.5, 2.0, (n, 4, 4)) * rng.choice([-1, 1], (n, 4, 4))
    if symmetric:
        m = 0.5 * (m + np.swapaxes(m, -1, -2)) + 3 * np.eye(4)
        dm = 0.5 * (dm + np.swapaxes(dm, -1, -2))
    return m, dm


def correct_dcoriolis(x, p) -> np.ndarray:
    """dc_ij/dx_k of the correct C~ (c11 = -p2 sin(x3) x4), shape (..., 4, 4, 8)."""
    x = np.asarray(x, float)
    out = pp.dcoriolis_section32(x, p)
    p2 = p[1]
    out[..., 0, 0, :] = 0.0
    out[..., 0, 0, 2] = -p2 * np.cos(x[..., 2]) * x[..., 3]
    out[..., 0, 0, 3] = -p2 * np.sin(x[..., 2])
    return out


def accelerations(m, h, u) -> np.ndarray:
    """theta'' = M^-1 (u - h), solved exactly."""
    return np.linalg.solve(m, (np.asarray(u) - np.asarray(h))[..., None])[..., 0]


# ============================================================================ ground truth, evaluated once
class Truth:
    """Drake's quantities at N_STATES random states within the joint limits (paper order)."""

    def __init__(self):
        self.params = ScaraParameters.from_urdf()
        self.p = self.params.p
        self.b = np.asarray(self.params.b)
        self.g_bar = self.params.g
        self.model = ScaraModel(self.params)
        self.ref = ref = DrakeReference()
        self.x, self.u = random_states(self.params, N_STATES, seed=SEED)
        self.q, self.v = split(self.x)
        n = N_STATES
        self.M = np.empty((n, 4, 4))
        self.dM = np.empty((n, 4, 4, 8))   # dM/dx_k, paper state order
        self.C = np.empty((n, 4))          # C(theta, theta') theta' = CalcBiasTerm
        self.dC = np.empty((n, 4, 8))
        self.G = np.empty((n, 4))
        self.xdot = np.empty((n, 8))
        self.A = np.empty((n, 8, 8))
        self.B = np.empty((n, 8, 4))
        self.A0 = np.empty((n, 8, 8))      # grad_x f = A at u = 0
        for s, (x, u) in enumerate(zip(self.x, self.u)):
            ad = InitializeAutoDiff(drake_from_paper(x))
            ref.plant_ad.SetPositionsAndVelocities(ref.context_ad, ad[:, 0])
            m_ad = ref.plant_ad.CalcMassMatrix(ref.context_ad).reshape(-1)
            self.M[s] = ExtractValue(m_ad).reshape(4, 4)
            self.dM[s] = ExtractGradient(m_ad).reshape(4, 4, 8)[..., DRAKE_INDEX_OF_PAPER]
            c_ad = ref.plant_ad.CalcBiasTerm(ref.context_ad)
            self.C[s] = ExtractValue(c_ad)[:, 0]
            self.dC[s] = ExtractGradient(c_ad)[:, DRAKE_INDEX_OF_PAPER]
            self.G[s] = ref.gravity(x)
            self.xdot[s] = ref.xdot(x, u)
            self.A[s], self.B[s] = ref.autodiff(x, u)
            self.A0[s], _ = ref.autodiff(x, np.zeros(4))
        self.d = self.v * self.b
        self.h = self.C + self.G + self.d
        # dh/dx_k: Coriolis from Drake, gravity constant, friction b_j on velocity x_{2j}
        self.dh = self.dC.copy()
        for j in range(4):
            self.dh[:, j, 2 * j + 1] += self.b[j]
        self.qdd = self.xdot[:, 1::2]
        self.cof = true_minors(self.M)
        self.det = np.linalg.det(self.M)


@functools.lru_cache(maxsize=1)
def truth() -> Truth:
    return Truth()


@pytest.fixture(scope="module")
def T() -> Truth:
    return truth()


def paper_route_A(T, m, h, cof, det, dcof_fn, ddet_fn, dM, dc_vec, reading="line_start", dg_fn=None):
    """A = grad_x f + sum_s grad_x g_s u_s assembled as section 3.2 prescribes:
    quotient rule (21)-(32) on the cofactor numerators, rows of grad_x g_s, and element
    derivatives. Ingredients are passed in, so either the printed or the exact ones are used.

    Args:
        m, h: the inertia matrix and c + g + d used; cof, det: its cofactors and determinant;
        dcof_fn(m, dm) -> dM_ij; ddet_fn(m, dm, cof, dcof) -> d det M;
        dM: (n, 4, 4, 8) element derivatives; dc_vec: (n, 4, 8) dC/dx_k;
        dg_fn(cof, dcof, det, ddet) -> (n, 8, 4) grad rows of g (default: the exact pattern).
    """
    n = T.x.shape[0]
    a = np.zeros((n, 8, 8))
    for r in range(4):
        a[:, 2 * r, 2 * r + 1] = 1.0
    dh = dc_vec.copy()
    for j in range(4):
        dh[:, j, 2 * j + 1] += T.b[j]
    eqs = {2: 21, 4: 24, 6: 27, 8: 30}
    for k in range(8):
        dm = dM[..., k]
        dcof = dcof_fn(m, dm)
        ddet = ddet_fn(m, dm, cof, dcof)
        for row, eq in eqs.items():
            num = pp.f_num_list(row, cof, h)
            dnum = pp.dfnum_printed(eq, cof, dcof, h, dh[..., k], reading=reading)
            a[:, row - 1, k] = pp.quotient_eq23(num, dnum, det, ddet)
        if dg_fn is None:
            dg = np.zeros((n, 8, 4))
            for (r, s), (sign, ij) in pp.G_LIST.items():
                i, j = divmod(ij, 10)
                dcij, cij = dcof[:, i - 1, j - 1], cof[:, i - 1, j - 1]
                dg[:, r - 1, s - 1] = sign * (dcij * det - cij * ddet) / det**2
        else:
            dg = dg_fn(cof, dcof, det, ddet)
        a[:, :, k] += np.einsum("nrs,ns->nr", dg, T.u)
    return a


# ============================================================================ E1, E2: p1, p3
def p_from_drake(T):
    """p1..p5 read off Drake's mass matrix: p1 = M11(th2 = pi/2), p2 = M11(0) - M11(pi/2),
    p3 = M22, p4 = M33, p5 = M44."""
    m0 = T.ref.mass_matrix(np.zeros(8))
    x90 = np.zeros(8)
    x90[2] = np.pi / 2
    m90 = T.ref.mass_matrix(x90)
    return np.array([m90[0, 0], m0[0, 0] - m90[0, 0], m0[1, 1], m0[2, 2], m0[3, 3]])


def effect_E1(T):
    p = T.p.copy()
    p[0] = pp.p1_printed(T.params)
    m = pp.mass_matrix_eq2(T.q, p)
    m[:, 1, :] = T.M[:, 1, :]   # isolate E1: row 2 as corrected
    return {"p1_printed": pp.p1_printed(T.params), "p1_drake": p_from_drake(T)[0],
            "p1_rel": abs(pp.p1_printed(T.params) / p_from_drake(T)[0] - 1),
            "M_rel": rel_err(m, T.M), "qdd_rel": rel_err(accelerations(m, T.h, T.u), T.qdd),
            "_qdd": accelerations(m, T.h, T.u)}


def test_E1_p1_printed_with_d1_for_d2(T):
    e = effect_E1(T)
    assert e["p1_rel"] > 0.02            # printed p1 is 2.7 % too large
    assert e["qdd_rel"] > 0.01
    assert rel_err(T.p, p_from_drake(T)) < TIGHT   # corrected p1..p5 are Drake's
    assert rel_err(T.model.mass_matrix(T.q), T.M) < TIGHT


def effect_E2(T):
    p = T.p.copy()
    p[2] = pp.p3_printed(T.params)
    m = np.array(T.M)
    m[:, 0, 1] = m[:, 1, 0] = p[2] + 0.5 * p[1] * np.cos(T.q[:, 1])   # only p3 replaced
    m[:, 1, 1] = p[2]
    return {"p3_printed": pp.p3_printed(T.params), "p3_drake": p_from_drake(T)[2],
            "M_rel": rel_err(m, T.M), "qdd_rel": rel_err(accelerations(m, T.h, T.u), T.qdd),
            "_qdd": accelerations(m, T.h, T.u)}


def test_E2_p3_printed_as_a_mass(T):
    e = effect_E2(T)
    assert e["p3_printed"] / e["p3_drake"] > 5     # 2.5 kg against 0.317 kg m^2
    assert e["M_rel"] > 0.5
    assert e["qdd_rel"] > 0.5
    assert abs(T.p[2] / p_from_drake(T)[2] - 1) < TIGHT


# ============================================================================ E3: m21, m22, "m34 = -p5"
def effect_E3(T):
    m = pp.mass_matrix_eq2(T.q, T.p)       # corrected p: only the printed row 2 is wrong
    return {"M_rel": rel_err(m, T.M), "asym": float(np.abs(m - np.swapaxes(m, 1, 2)).max()),
            "qdd_rel": rel_err(accelerations(m, T.h, T.u), T.qdd),
            "_qdd": accelerations(m, T.h, T.u)}


def test_E3_m21_m22_use_p2(T):
    e = effect_E3(T)
    m = pp.mass_matrix_eq2(T.q, T.p)
    assert wrong_set(m, T.M) == {21, 22}
    assert e["asym"] > 0.5                  # the printed M is not symmetric
    assert e["M_rel"] > 0.1 and e["qdd_rel"] > 0.5
    # the element list after eq. (3): no m24, and m34 given twice with different values
    names = [n for n, _ in pp.mass_element_list_section2(T.q[0], T.p)]
    values = dict()
    for n, val in pp.mass_element_list_section2(T.q[0], T.p):
        values.setdefault(n, []).append(val)
    assert "m24" not in names and names.count("m34") == 2 and values["m34"] == [-T.p[4], 0.0]
    assert T.M[0, 1, 3] == pytest.approx(-T.p[4]) and T.M[0, 2, 3] == 0.0   # m24 = -p5, m34 = 0
    assert rel_err(T.model.mass_matrix(T.q), T.M) < TIGHT


# ============================================================================ E4: c11
def dC_eq51_70(T, dc, cmat=None):
    cmat = T.model.coriolis_matrix(T.q, T.v) if cmat is None else cmat
    return pp.dcoriolis_vector_eq51_70(cmat, dc, T.x)


def effect_E4(T):
    c3 = pp.coriolis_vector_eq6(pp.coriolis_matrix_eq3(T.q, T.v, T.p), T.v)
    cm32 = T.model.coriolis_matrix(T.q, T.v)
    cm32[:, 0, 0] = pp.c11_section32(T.x, T.p)
    c32 = pp.coriolis_vector_eq6(cm32, T.v)
    dC_printed = dC_eq51_70(T, pp.dcoriolis_section32(T.x, T.p), cm32)
    return {"C_rel_eq3": rel_err(c3, T.C), "C_rel_sec32": rel_err(c32, T.C),
            "qdd_rel_eq3": rel_err(accelerations(T.M, c3 + T.G + T.d, T.u), T.qdd),
            "_qdd_eq3": accelerations(T.M, c3 + T.G + T.d, T.u),
            "dC_rel": rel_err(dC_printed, T.dC)}


def test_E4_c11_angle(T):
    e = effect_E4(T)
    assert e["C_rel_eq3"] > 0.1 and e["C_rel_sec32"] > 0.1
    assert e["qdd_rel_eq3"] > 0.01
    assert e["dC_rel"] > 0.1
    # the printed derivatives: d/dx1 non-zero, d/dx3 = 0 -- the correct ones are the reverse
    dc = pp.dcoriolis_section32(T.x, T.p)
    assert np.abs(dc[:, 0, 0, 0]).max() > 0 and np.all(dc[:, 0, 0, 2] == 0)
    # corrected: C~ theta' (eq. 6) and its derivatives assembled by eqs. (51)-(70)
    corrected = pp.coriolis_vector_eq6(T.model.coriolis_matrix(T.q, T.v), T.v)
    assert rel_err(corrected, T.C) < TIGHT
    assert rel_err(dC_eq51_70(T, correct_dcoriolis(T.x, T.p)), T.dC) < TIGHT


# ============================================================================ E5: eq. (7)
def effect_E5(T):
    c7 = pp.coriolis_vector_eq7(T.model.coriolis_matrix(T.q, T.v), T.v)
    return {"C_rel": rel_err(c7, T.C), "c2_rel": rel_err(c7[:, 1], T.C[:, 1]),
            "qdd_rel": rel_err(accelerations(T.M, c7 + T.G + T.d, T.u), T.qdd),
            "_qdd": accelerations(T.M, c7 + T.G + T.d, T.u)}


def test_E5_eq7_velocity_indices(T):
    e = effect_E5(T)
    c7 = pp.coriolis_vector_eq7(T.model.coriolis_matrix(T.q, T.v), T.v)
    assert rel_err(c7[:, 0], T.C[:, 0]) < TIGHT        # row 1 is right
    assert e["c2_rel"] > 0.5                           # c21 dth2 for c21 dth1
    assert np.all(c7[:, 2:] == 0)                      # c31 dth3, c41 dth4: zero factors here
    # on a generic C~ the first column of rows 2-4 is wrong
    rng = np.random.default_rng(1)
    cm, v = rng.normal(size=(4, 4)), rng.normal(size=4)
    arr = pp.coriolis_array_eq7(cm, v)
    bad = {(i + 1, j + 1) for i in range(4) for j in range(4) if not np.isclose(arr[i, j], cm[i, j] * v[j])}
    assert bad == {(2, 1), (3, 1), (4, 1)}
    assert rel_err(T.model.coriolis(T.q, T.v), T.C) < TIGHT


# ============================================================================ E6: cofactors of eq. (4)
WRONG_COFACTORS_GENERIC = {11, 13, 22, 23, 32, 33, 41, 42}
WRONG_COFACTORS_SCARA = {13, 22, 23, 32, 33}


def effect_E6(T):
    cof = pp.cofactors_eq4(T.M)
    det = pp.det_eq4(T.M, cof)
    inv = pp.inverse_eq4(cof, det)
    cof_lit = pp.cofactors_eq4(T.M, literal=True)
    inv_lit = pp.inverse_eq4(cof_lit, pp.det_eq4(T.M, cof_lit))
    minv = np.linalg.inv(T.M)
    return {"cof_rel": rel_err(cof, T.cof), "inv_rel": rel_err(inv, minv),
            "qdd_rel": rel_err(np.einsum("nij,nj->ni", inv, T.u - T.h), T.qdd),
            "_qdd": np.einsum("nij,nj->ni", inv, T.u - T.h),
            "inv_rel_literal": rel_err(inv_lit, minv),
            "qdd_rel_literal": rel_err(np.einsum("nij,nj->ni", inv_lit, T.u - T.h), T.qdd),
            "_qdd_literal": np.einsum("nij,nj->ni", inv_lit, T.u - T.h),
            "wrong_literal_scara": wrong_set(cof_lit, T.cof)}


def test_E6_cofactors_generic_matrix():
    m, _ = generic_matrices()
    assert wrong_set(pp.cofactors_eq4(m), true_minors(m)) == WRONG_COFACTORS_GENERIC
    # read literally, A(P1) - B(P2 + C)(P3) is wrong for every one of the 16
    assert wrong_set(pp.cofactors_eq4(m, literal=True), true_minors(m)) == set(ALL_IJ)
    # symmetric matrices: M32's m12-for-m21 slips are harmless, its m42m24 slip is not
    ms, _ = generic_matrices(symmetric=True)
    assert wrong_set(pp.cofactors_eq4(ms), true_minors(ms)) == WRONG_COFACTORS_GENERIC
    # the printed M42 is the first-column expansion of M24 (rows 1,3,4; columns 1,2,3) with
    # m22 for m32, m44 for m42 and m31 for m13:  printed - M24 = m11 m43 (m22 - m32)
    # + m31 m13 (m44 - m42) + m41 m32 (m13 - m31)
    a = pp.Idx(m)
    closed = (a[11] * a[43] * (a[22] - a[32]) + a[31] * a[13] * (a[44] - a[42])
              + a[41] * a[32] * (a[13] - a[31]))
    assert rel_err(pp.cofactors_eq4(m)[:, 3, 1] - true_minors(m)[:, 1, 3], closed) < 1e-10


def test_E6_cofactors_scara(T):
    cof = pp.cofactors_eq4(T.M)
    assert wrong_set(cof, T.cof) == WRONG_COFACTORS_SCARA
    invisible = WRONG_COFACTORS_GENERIC - WRONG_COFACTORS_SCARA     # M11, M41, M42
    for ij in invisible:
        i, j = divmod(ij, 10)
        assert rel_err(cof[:, i - 1, j - 1], T.cof[:, i - 1, j - 1]) < INVISIBLE
    # closed forms of (printed - true) for the visible ones, m11 = p1 + p2 cos(th2)
    p1, p2, p3, p4, p5 = T.p
    m11 = T.M[:, 0, 0]
    closed = {13: -p4 * p5**2 + 0 * m11, 22: -p4 * p5 * (m11 - p5), 23: m11 * p5**2, 32: -m11 * p5**2,
              33: -p2 * p5**2 * np.cos(T.q[:, 1])}
    for ij, val in closed.items():
        assert rel_err(cof[:, ij // 10 - 1, ij % 10 - 1] - T.cof[:, ij // 10 - 1, ij % 10 - 1], val) < 1e-10
    assert np.all(cof[:, 1, 1] == 0)        # the printed M22 vanishes identically for this robot
    # M33's reversed last factor is m14 (m21 m42 - m22 m41) = p2 p5^2 cos(th2) / 2: zero only at cos = 0
    x90 = np.zeros(8)
    x90[2] = np.pi / 2
    m90 = T.ref.mass_matrix(x90)
    assert abs(pp.cofactors_eq4(m90)[2, 2] - true_minors(m90)[2, 2]) < 1e-15
    e = effect_E6(T)
    assert e["inv_rel"] > 0.01 and e["qdd_rel"] > 0.5
    assert e["inv_rel_literal"] > 0.1
    assert e["wrong_literal_scara"] == set(ALL_IJ) - {31, 34, 43}
    # wrong entries of the printed M^-1: (2,2) [M22], (2,3) [M32], (3,1) [M13], (3,2) [M23], (3,3) [M33]
    inv = pp.inverse_eq4(cof, pp.det_eq4(T.M, cof))
    assert wrong_set(inv, np.linalg.inv(T.M)) == {22, 23, 31, 32, 33}
    assert np.all(inv[:, 1, 1] == 0)        # theta2'' would not respond to u2 at all
    # det M and the arrangement of eq. (4) are right: with the true minors they give Drake's inverse
    assert rel_err(pp.det_eq4(T.M, pp.cofactors_eq4(T.M)), T.det) < TIGHT
    assert rel_err(pp.inverse_eq4(T.cof, pp.det_eq4(T.M, T.cof)), np.linalg.inv(T.M)) < TIGHT
    assert rel_err(T.model.mass_matrix_inverse(T.q), np.linalg.inv(T.M)) < TIGHT


# ============================================================================ E7: eq. (10) entry (3,4)
def test_E7_eq10_entry_34(T):
    m, _ = generic_matrices()
    c = true_minors(m)
    det = np.linalg.det(m)
    exact = np.linalg.inv(m)
    assert rel_err(pp.arrange(pp.INVERSE_EQ9, c, det), exact) < TIGHT     # eq. (9) is right
    assert wrong_set(pp.input_matrix_eq10(c, det), exact) == {34}         # eq. (10) is not
    ms, _ = generic_matrices(symmetric=True)                              # M34 = M43 if M = M^T
    assert rel_err(pp.input_matrix_eq10(true_minors(ms), np.linalg.det(ms)), np.linalg.inv(ms)) < TIGHT
    # the SCARA: M34 = M43 = 0 (the quill decouples), so B(6, 4) = 0 either way
    b10 = pp.input_matrix_eq10(T.cof, T.det)
    assert np.all(np.abs(T.cof[:, [2, 3], [3, 2]]) < 1e-18)
    assert rel_err(b10, T.B[:, 1::2, :]) < TIGHT
    assert rel_err(T.model.g(T.x), T.B) < TIGHT


# ============================================================================ E8: m12 in section 3.2
def a_from_dM(T, dM):
    """A with every ingredient Drake's except the element derivatives dM/dx_k:
    d theta''/dx_k = -M^-1 (dM/dx_k theta'' + dh/dx_k)."""
    a = np.array(T.A)
    minv = np.linalg.inv(T.M)
    for k in range(8):
        w = np.einsum("nij,nj->ni", dM[..., k], T.qdd) + T.dh[..., k]
        a[:, 1::2, k] = -np.einsum("nij,nj->ni", minv, w)
    return a


def a_from_dM_printed(T):
    return a_from_dM(T, pp.dmass_section32(T.x, T.p))


def a_E9(T):
    return paper_route_A(T, T.M, T.h, T.cof, T.det, pp.dcofactors_eq33_48, pp.ddet_eq49, T.dM, T.dC)


def effect_E8(T):
    dM = pp.dmass_section32(T.x, T.p)
    m = np.array(T.M)
    m[:, 0, 1] = m[:, 1, 0] = pp.m12_section32(T.x, T.p)
    a = a_from_dM(T, dM)
    return {"M_rel": rel_err(m, T.M), "dM_rel": rel_err(dM, T.dM), "A_rel": rel_err(a, T.A),
            "A_col3_rel": rel_err(a[:, :, 2], T.A[:, :, 2]), "A_col4_rel": rel_err(a[:, :, 3], T.A[:, :, 3])}


def test_E8_m12_derivatives(T):
    e = effect_E8(T)
    assert e["M_rel"] > 0.1
    assert e["dM_rel"] > 0.5
    assert e["A_col3_rel"] > 0.05 and e["A_col4_rel"] > 0.05
    assert pp.m22_section32(T.p) == T.p[1] != pytest.approx(T.M[0, 1, 1])
    # corrected dm12/dx3 = -0.5 p2 sin(x3), dm12/dx4 = 0: Drake's dM/dx
    dM = pp.dmass_section32(T.x, T.p)
    dM[..., 0, 1, 2] = dM[..., 1, 0, 2] = -0.5 * T.p[1] * np.sin(T.x[:, 2])
    dM[..., 0, 1, 3] = dM[..., 1, 0, 3] = 0.0
    assert rel_err(dM, T.dM) < TIGHT
    assert rel_err(a_from_dM(T, T.dM), T.A) < TIGHT


# ============================================================================ E9: eqs. (33)-(48)
#: printed lines (1-6) of eqs. (33)-(48) that are wrong for a generic matrix, by cofactor M_ij
WRONG_DCOF_LINES = {11: [4], 12: [2], 13: [2, 3, 4], 14: [2, 4], 21: [2], 22: [1, 2, 3, 4, 5, 6],
                    23: [3, 4], 24: [5, 6], 31: [], 32: [1, 2, 3, 4, 5, 6], 33: [5, 6], 34: [6],
                    41: [1, 2, 3, 4], 42: [1, 2, 3, 4, 5, 6], 43: [], 44: [1, 3, 4]}
#: ... and those wrong for the SCARA (dM/dx3 has only dm11, dm12 = dm21 non-zero)
WRONG_DCOF_LINES_SCARA = {22: [1], 23: [3], 32: [1], 33: [6], 44: [1, 3, 4]}
WRONG_DCOF_GENERIC = {ij for ij, lines in WRONG_DCOF_LINES.items() if lines}
WRONG_DCOF_SCARA = set(WRONG_DCOF_LINES_SCARA)


def exact_dcof(m, dm):
    return true_dminors(m, dm)


def effect_E9(T):
    dcof = pp.dcofactors_eq33_48(T.M, T.dM[..., 2])
    exact = true_dminors(T.M, T.dM[..., 2])
    a = paper_route_A(T, T.M, T.h, T.cof, T.det, pp.dcofactors_eq33_48, pp.ddet_eq49, T.dM, T.dC)
    return {"dcof_rel": rel_err(dcof, exact), "A_rel": rel_err(a, T.A),
            "A_col3_rel": rel_err(a[:, :, 2], T.A[:, :, 2])}


def test_E9_cofactor_derivatives_generic():
    m, dm = generic_matrices()
    exact = true_dminors(m, dm)
    # the exact-derivative helper itself, against central differences
    h = 1e-6
    fd = (true_minors(m + h * dm) - true_minors(m - h * dm)) / (2 * h)
    assert rel_err(exact, fd) < 1e-8
    assert wrong_set(pp.dcofactors_eq33_48(m, dm), exact) == WRONG_DCOF_GENERIC
    assert wrong_lines(m, dm) == WRONG_DCOF_LINES
    # the correct lines do sum to the exact derivative
    for ij in ALL_IJ:
        assert rel_err(sum(correct_dcofactor_lines(m, dm, ij)), exact[:, ij // 10 - 1, ij % 10 - 1]) < TIGHT
    # symmetric matrices and directions: the same 14 are wrong
    ms, dms = generic_matrices(symmetric=True)
    assert wrong_set(pp.dcofactors_eq33_48(ms, dms), true_dminors(ms, dms)) == WRONG_DCOF_GENERIC
    # eq. (46) differentiates the first-column expansion of M24 (rows 1,3,4; columns 1,2,3),
    # not M42, with one slip in line 2 (m32 dm42 for m32 dm43): for M = M^T it is off by m11 m32 (dm42 - dm43)
    a, d = pp.Idx(ms), pp.Idx(dms)
    d46 = pp.dcofactors_eq33_48(ms, dms)[:, 3, 1]
    assert rel_err(d46 - true_dminors(ms, dms)[:, 1, 3], a[11] * a[32] * (d[42] - d[43])) < 1e-10


def test_E9_cofactor_derivatives_scara(T):
    assert np.count_nonzero(np.abs(T.dM).max(axis=0) > 0) == 3         # only m11, m12, m21 ...
    assert np.all(T.dM[..., [0, 1, 3, 4, 5, 6, 7]] == 0)                # ... and only along x3
    dcof = pp.dcofactors_eq33_48(T.M, T.dM[..., 2])
    exact = true_dminors(T.M, T.dM[..., 2])
    assert wrong_set(dcof, exact) == WRONG_DCOF_SCARA
    assert {ij: k for ij, k in wrong_lines(T.M, T.dM[..., 2]).items() if k} == WRONG_DCOF_LINES_SCARA
    # closed forms of (printed - exact), s = sin(th2), c = cos(th2)
    p1, p2, p3, p4, p5 = T.p
    s, c = np.sin(T.q[:, 1]), np.cos(T.q[:, 1])
    err = dcof - exact
    closed = {22: p2 * p4 * p5 * s, 23: 0.5 * p2 * p4 * p5 * s, 32: p2 * p5**2 * s, 33: p2 * p5**2 * s,
              44: 0.5 * p2 * p4 * s * (p3 - p2 * c)}
    for ij, val in closed.items():
        assert rel_err(err[:, ij // 10 - 1, ij % 10 - 1], val) < 1e-10
    for ij in WRONG_DCOF_GENERIC - WRONG_DCOF_SCARA:
        i, j = divmod(ij, 10)
        assert rel_err(dcof[:, i - 1, j - 1], exact[:, i - 1, j - 1]) < INVISIBLE
    # eq. (49) with the printed dM11..dM14 (invisibly wrong here) is exact for the SCARA
    ddet = pp.ddet_eq49(T.M, T.dM[..., 2], T.cof, dcof)
    assert rel_err(ddet, exact_ddet(T.cof, T.dM[..., 2])) < TIGHT
    e = effect_E9(T)
    assert e["A_col3_rel"] > 0.01
    # the same route with the exact minor derivatives is Drake's A
    a = paper_route_A(T, T.M, T.h, T.cof, T.det, exact_dcof, pp.ddet_eq49, T.dM, T.dC)
    assert rel_err(a, T.A) < TIGHT


# ============================================================================ E10: grad_x g rows
def test_E10_dg64_uses_M33(T):
    differing = {rs for rs in pp.DG_PRINTED if pp.DG_PRINTED[rs] != pp.G_LIST[rs]}
    assert differing == {(6, 4)}                 # of all 16 printed rows only dg64/dx_i is wrong
    m, dm = generic_matrices()
    cof, dcof = true_minors(m), true_dminors(m, dm)
    det = np.linalg.det(m)
    ddet = exact_ddet(cof, dm)
    exact = -np.einsum("nij,njk,nkl->nil", np.linalg.inv(m), dm, np.linalg.inv(m))   # d(M^-1)
    printed = pp.dg_printed(cof, dcof, det, ddet)
    assert rel_err(printed[:, [1, 3, 5, 7], :][:, :, :3], exact[:, :, :3]) < 1e-10
    assert rel_err(printed[:, [1, 3, 7], 3], exact[:, [0, 1, 3], 3]) < 1e-10
    assert rel_err(printed[:, 5, 3], exact[:, 2, 3]) > 0.1
    # the SCARA: M33/det M = (M^-1)_33 = 1/p4 is constant, so -d(M33/det M) = 0 = d g64 here
    dcof_s = true_dminors(T.M, T.dM[..., 2])
    ddet_s = exact_ddet(T.cof, T.dM[..., 2])
    ps = pp.dg_printed(T.cof, dcof_s, T.det, ddet_s)
    minv = np.linalg.inv(T.M)
    exact_s = -np.einsum("nij,njk,nkl->nil", minv, T.dM[..., 2], minv)
    assert np.abs(ps[:, 5, 3]).max() < 1e-13 and np.abs(exact_s[:, 2, 3]).max() < 1e-13
    assert rel_err(ps[:, 1::2, :], exact_s) < TIGHT
    # ... unless the printed dM33 of eq. (43) (E9) is used with it
    pb = pp.dg_printed(T.cof, pp.dcofactors_eq33_48(T.M, T.dM[..., 2]), T.det, ddet_s)
    assert np.abs(pb[:, 5, 3]).max() > 1e-3


# ============================================================================ E11: eqs. (21)-(32)
def test_E11_d_plus_1(T):
    c = T.model.coriolis(T.q, T.v)
    f_printed = np.stack([pp.f_num_section32(k, T.cof, c, T.G, T.d) for k in (2, 4, 6, 8)], -1)
    f_list = np.stack([pp.f_num_list(k, T.cof, T.h) for k in (2, 4, 6, 8)], -1)
    f_drake = np.array([T.ref.xdot(x, np.zeros(4))[1::2] for x in T.x])
    assert rel_err(f_list / T.det[:, None], f_drake) < TIGHT
    # "d + 1" read as d1 + 1: a spurious unit torque on theta1, -(M^-1) e1
    assert rel_err(f_printed / T.det[:, None], f_drake) > 1e-3
    spurious = f_printed / T.det[:, None] - f_drake
    assert rel_err(spurious, -np.linalg.inv(T.M)[:, :, 0]) < 1e-9


def test_E11_sign_pattern_eq24_eq30(T):
    rng = np.random.default_rng(3)
    cof, dcof = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    h, dh = rng.normal(size=4), rng.normal(size=4)
    for eq, row in ((21, 2), (24, 4), (27, 6), (30, 8)):
        exact = sum(s * (dcof[ij // 10 - 1, ij % 10 - 1] * h[j] + cof[ij // 10 - 1, ij % 10 - 1] * dh[j])
                    for j, (s, ij) in enumerate(pp.F_NUM[row]))
        start = pp.dfnum_printed(eq, cof, dcof, h, dh, reading="line_start")
        end = pp.dfnum_printed(eq, cof, dcof, h, dh, reading="line_end")
        assert start == pytest.approx(exact, rel=1e-14)
        if eq in (21, 27):
            assert end == start                                    # every break consistent
        else:
            assert abs(end - exact) > 1e-3                         # "+ // -" and "- // +"
    # on the SCARA, via the quotient rule (23)-(32) with exact minors and derivatives
    route = functools.partial(paper_route_A, T, T.M, T.h, T.cof, T.det, exact_dcof, pp.ddet_eq49, T.dM, T.dC)
    a_start, a_end = route(reading="line_start"), route(reading="line_end")
    assert rel_err(a_start, T.A) < TIGHT
    assert rel_err(a_end[:, [1, 5], :], T.A[:, [1, 5], :]) < TIGHT
    assert rel_err(a_end[:, 3, :], T.A[:, 3, :]) > 0.01 and rel_err(a_end[:, 7, :], T.A[:, 7, :]) > 0.01


# ============================================================================ E12: typos in (16), (49)-(70)
def test_E12_typos_eq16_eq49_70(T):
    # eq. (16) read as grad_x f + sum_i grad_x g_i u_i (u_i, not "u"; at u*, not "u1*")
    grads = []
    for s in range(4):
        e = np.zeros(4)
        e[s] = 1.0
        grads.append(np.array([T.ref.autodiff(x, e)[0] for x in T.x]) - T.A0)
    a16 = T.A0 + sum(g * T.u[:, s, None, None] for s, g in enumerate(grads))
    assert rel_err(a16, T.A) < 1e-10
    # eqs. (64), (69): "dc3/dx6 = dc3/dx6 x2 + ...", taken literally an implicit equation
    # whose solution (x2 != 1) is 0 -- harmless here; the whole of (51)-(70) then is Drake's dC/dx
    dc_lit = dC_eq51_70(T, correct_dcoriolis(T.x, T.p))
    assert np.all(dc_lit[:, 2:, 5] == 0)
    assert rel_err(dc_lit, T.dC) < TIGHT
    # the zero claims with the wrong subscripts hold in Drake: dm14/dx4 = dm41/dx4 = 0
    # (printed twice as dm41/dx3), dm32/dx1 = 0 (printed dm23/dx1 twice), dg_1s/dx_i = 0
    # ("dg11/dx1 = 0 for i = 1..8"), dc33/dx_i = dc34/dx_i = 0 ("dc33/dx1 = 0 for i = ...")
    assert np.all(T.dM[:, [0, 3], [3, 0], 3] == 0) and np.all(T.dM[:, 2, 1, 0] == 0)
    for g in grads:
        assert np.all(g[:, 0::2, :] == 0)
    assert np.all(correct_dcoriolis(T.x, T.p)[:, 2, 2:, :] == 0)


# ============================================================================ E13: eq. (18)-(20)
def effect_E13(T, n=5):
    out_p, out_c, f0s = [], [], []
    for x, u in zip(T.x[:n], T.u[:n]):
        T.ref._set(x, u)
        lin = FirstOrderTaylorApproximation(
            T.ref.plant, T.ref.context, input_port_index=T.ref.port.get_index(),
            output_port_index=OutputPortSelection.kNoOutput)
        f0 = paper_from_drake(lin.f0())
        a, b = T.ref.taylor(x, u)
        f_star = T.ref.xdot(x, np.zeros(4))
        out_p.append(pp.taylor_remainder_eq19(a, b, x, u, f_star))
        out_c.append(-a @ x + f_star)
        f0s.append(f0)
    return np.array(out_p), np.array(out_c), np.array(f0s)


def test_E13_taylor_remainder_extra_g_u(T):
    printed, corrected, f0 = effect_E13(T)
    assert rel_err(corrected, f0) < 1e-10
    assert rel_err(printed, f0) > 0.1
    b = np.array([T.ref.taylor(x, u)[1] for x, u in zip(T.x[:5], T.u[:5])])
    assert rel_err(printed - f0, np.einsum("nij,nj->ni", b, T.u[:5])) < 1e-10   # the excess is B u*


# ============================================================================ the printed model as a whole
def printed_model_accelerations(T, cofactors=False):
    """theta'' from the printed p (E1, E2), M of eq. (2) (E3) and C~ of eq. (3) (E4) via eq. (6);
    with ``cofactors`` also M^-1 from the printed eq. (4) (E6, parenthesis repaired) and the C
    vector of eq. (7) (E5)."""
    p = pp.p_printed(T.params)
    m = pp.mass_matrix_eq2(T.q, p)
    cm = pp.coriolis_matrix_eq3(T.q, T.v, p)
    g = pp.gravity_eq3(p, T.g_bar)
    d = pp.friction_eq3(T.v, T.b)
    if not cofactors:
        return accelerations(m, pp.coriolis_vector_eq6(cm, T.v) + g + d, T.u)
    cof = pp.cofactors_eq4(m)
    inv = pp.inverse_eq4(cof, pp.det_eq4(m, cof))
    return np.einsum("nij,nj->ni", inv, T.u - (pp.coriolis_vector_eq7(cm, T.v) + g + d))


def printed_A(T):
    """A assembled entirely from the printed section 3 (E1-E4, E6, E8-E10; eqs. (21)-(32)
    read with the line-start operators and d1 for "d + 1")."""
    p = pp.p_printed(T.params)
    m = pp.mass_matrix_eq2(T.q, p)
    m[:, 0, 1] = m[:, 1, 0] = pp.m12_section32(T.x, p)       # section 3.2's m12 = m21
    cm = pp.coriolis_matrix_eq3(T.q, T.v, p)
    cm[:, 0, 0] = pp.c11_section32(T.x, p)
    h = pp.coriolis_vector_eq6(cm, T.v) + pp.gravity_eq3(p, T.g_bar) + pp.friction_eq3(T.v, T.b)
    cof = pp.cofactors_eq4(m)
    det = pp.det_eq4(m, cof)
    dc = pp.dcoriolis_vector_eq51_70(cm, pp.dcoriolis_section32(T.x, p), T.x)
    return paper_route_A(T, m, h, cof, det, pp.dcofactors_eq33_48, pp.ddet_eq49,
                         pp.dmass_section32(T.x, p), dc, dg_fn=pp.dg_printed)


def test_printed_model_as_a_whole(T):
    qdd = printed_model_accelerations(T)
    assert rel_err(qdd, T.qdd) > 0.5
    assert rel_err(printed_model_accelerations(T, cofactors=True), T.qdd) > 0.5
    assert rel_err(printed_A(T), T.A) > 0.5
    assert rel_err(T.model.xdot(T.x, T.u), T.xdot) < TIGHT
    a, b = T.model.jacobians(T.x, T.u)
    assert rel_err(a, T.A) < 1e-10 and rel_err(b, T.B) < TIGHT


# ============================================================================ report
def rms_rel(ours, theirs) -> list:
    """Per-column RMS error over the states divided by the RMS of the truth (joint by joint)."""
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    return [float(np.sqrt(np.mean((ours[:, j] - theirs[:, j]) ** 2) / np.mean(theirs[:, j] ** 2)))
            for j in range(theirs.shape[1])]


def fro_rel(a, b):
    """(median, max) over the states of |a - b|_F / |b|_F."""
    err = np.linalg.norm(a - b, axis=(-2, -1)) / np.linalg.norm(b, axis=(-2, -1))
    return float(np.median(err)), float(err.max())


def report():
    t = truth()
    fmt = lambda v: f"{v:.3g}"  # noqa: E731
    rows = [("E1", effect_E1(t)), ("E2", effect_E2(t)), ("E3", effect_E3(t)), ("E4", effect_E4(t)),
            ("E5", effect_E5(t)), ("E6", effect_E6(t)), ("E8", effect_E8(t)), ("E9", effect_E9(t))]
    for name, e in rows:
        shown = {k: (fmt(v) if isinstance(v, float) else v) for k, v in e.items() if not k.startswith("_")}
        print(name, shown)
        for k, v in e.items():
            if k.startswith("_qdd"):
                print(f"   {k} RMS rel error per joint:", [fmt(r) for r in rms_rel(v, t.qdd)])
    e4, e5 = effect_E4(t), effect_E5(t)  # noqa: F841
    c3 = pp.coriolis_vector_eq6(pp.coriolis_matrix_eq3(t.q, t.v, t.p), t.v)
    c7 = pp.coriolis_vector_eq7(t.model.coriolis_matrix(t.q, t.v), t.v)
    print("E4 C RMS rel per component (eq. 3):", [fmt(r) for r in rms_rel(c3, t.C)[:2]])
    print("E5 C RMS rel per component (eq. 7):", [fmt(r) for r in rms_rel(c7, t.C)[:2]])
    c = t.model.coriolis(t.q, t.v)
    f_pr = np.stack([pp.f_num_section32(k, t.cof, c, t.G, t.d) for k in (2, 4, 6, 8)], -1) / t.det[:, None]
    f_dr = np.array([t.ref.xdot(x, np.zeros(4))[1::2] for x in t.x])
    print("E11 'd + 1': drift RMS rel per joint:", [fmt(r) for r in rms_rel(f_pr, f_dr)])
    route = functools.partial(paper_route_A, t, t.M, t.h, t.cof, t.det, exact_dcof, pp.ddet_eq49, t.dM, t.dC)
    a_end = route(reading="line_end")
    print("E11 line-end reading of (24), (30): |A - A_drake|_F/|A_drake|_F (median, max):",
          [fmt(v) for v in fro_rel(a_end, t.A)])
    printed, corrected, f0 = effect_E13(t)
    print("E13 |B u*| / |f0| median:", fmt(float(np.median(np.linalg.norm(printed - f0, axis=1)
                                                              / np.linalg.norm(f0, axis=1)))))
    print("E13 d~ rel err", fmt(rel_err(printed, f0)), "corrected", fmt(rel_err(corrected, f0)))
    for cof in (False, True):
        q = printed_model_accelerations(t, cofactors=cof)
        print("whole printed model, cofactors", cof, "max rel", fmt(rel_err(q, t.qdd)))
        print("   RMS rel error per joint:", [fmt(r) for r in rms_rel(q, t.qdd)])
        print("   per joint max rel", [fmt(rel_err(q[:, j], t.qdd[:, j])) for j in range(4)])
    a = printed_A(t)
    print("printed A max rel", fmt(rel_err(a, t.A)))
    print("   |A_printed - A|_F / |A|_F (median, max):", [fmt(v) for v in fro_rel(a, t.A)])
    for name, fn in (("E8", a_from_dM_printed), ("E9", a_E9)):
        print(f"   {name} alone: |A - A_drake|_F / |A_drake|_F (median, max):",
              [fmt(v) for v in fro_rel(fn(t), t.A)])
    b_med = np.median(np.linalg.norm(np.einsum("nij,nj->ni", t.B, t.u), axis=1))
    print("   |B u*| median", fmt(b_med))
    print("N_STATES", N_STATES, "SEED", SEED)


if __name__ == "__main__":
    report()
