"""The model and Jacobian formulas of Rigatos et al. (Robotica 2023), eq. (1)-(70), AS PRINTED.

Every function here transcribes one printed quantity literally, errors included; the
docstring quotes the printed text and names its equation. Nothing here is used by the
package: tests/test_errata.py evaluates these printed forms against Drake's
MultibodyPlant (and against the true minors/derivatives of generic matrices) to
document docs/ERRATA.md.

Conventions:
* ``a[ij]`` is the paper's element name m_ij of a 4x4 matrix ``m`` (shape ``(..., 4, 4)``),
  see :class:`Idx`; ``d[ij]`` the same element of its derivative ``dm``.
* Cofactors are returned as arrays ``cof[..., i-1, j-1] = M_ij`` (the paper's
  "subdeterminant" M_ij, i.e. the minor: det of m without row i and column j).
* States follow eq. (11): x = [th1, dth1, th2, dth2, th3, dth3, th4, dth4].
* Unless the printed p itself is the erratum (E1, E2), functions take the project's
  corrected p = ScaraParameters.p.
"""

from __future__ import annotations

import numpy as np


class Idx:
    """``Idx(m)[ij]`` -> ``m[..., i-1, j-1]``: the paper's two-digit element names."""

    def __init__(self, m):
        self.m = np.asarray(m, dtype=float)

    def __getitem__(self, ij: int):
        i, j = divmod(ij, 10)
        return self.m[..., i - 1, j - 1]


# ============================================================================ p1..p5 (text after eq. 3)
def p1_printed(params) -> float:
    """p1 as printed after eq. (3):

    "p1 = sum_{i=1}^4 I_i + m1 d1^2 + m2 (d1^2 + l1^2) + (m3 + m4)(l1^2 + l2^2)"  (E1)
    """
    m1, m2, m3, m4 = params.m
    l1, l2 = params.l
    d1, _ = params.d
    return sum(params.I) + m1 * d1**2 + m2 * (d1**2 + l1**2) + (m3 + m4) * (l1**2 + l2**2)


def p3_printed(params) -> float:
    """p3 as printed after eq. (3): "p3 = m3 + m4"  (E2)."""
    return params.m[2] + params.m[3]


def p_printed(params) -> np.ndarray:
    """p1..p5 as printed: "p2 = 2[l1 d2 m2 + l1 l2 (m3 + m4)], p4 = m3 + m4, p5 = I4" are
    as printed (and correct); p1 and p3 are the printed ones (E1, E2)."""
    m1, m2, m3, m4 = params.m
    l1, l2 = params.l
    _, d2 = params.d
    return np.array([p1_printed(params), 2.0 * (l1 * d2 * m2 + l1 * l2 * (m3 + m4)),
                     p3_printed(params), m3 + m4, params.I[3]])


# ============================================================================ eq. (2)-(3)
def mass_matrix_eq2(q, p) -> np.ndarray:
    """M(theta) of eq. (2), as printed:

    ( p1 + p2 cos(th2)     p3 + 0.5 p2 cos(th2)  0   -p5 )
    ( p2 + 0.5 p2 cos(th2) p2                    0   -p5 )
    ( 0                    0                     p4   0  )
    ( -p5                  -p5                   0   p5  )          (E3: row 2)
    """
    q = np.asarray(q, float)
    p1, p2, p3, p4, p5 = p
    c2 = np.cos(q[..., 1])
    m = np.zeros(q.shape[:-1] + (4, 4))
    m[..., 0, 0] = p1 + p2 * c2
    m[..., 0, 1] = p3 + 0.5 * p2 * c2
    m[..., 0, 3] = -p5
    m[..., 1, 0] = p2 + 0.5 * p2 * c2
    m[..., 1, 1] = p2
    m[..., 1, 3] = -p5
    m[..., 2, 2] = p4
    m[..., 3, 0] = m[..., 3, 1] = -p5
    m[..., 3, 3] = p5
    return m


def mass_element_list_section2(q, p) -> list:
    """The element list after eq. (3), in printed order, as (name, value) pairs:

    "m11 = p1 + p2 cos(th2), m12 = p3 + 0.5 p2 cos(th2), m13 = 0, m14 = -p5,
     m21 = p2 + 0.5 p2 cos(th2), m22 = p2, m23 = 0, m34 = -p5, m31 = 0, m32 = 0,
     m33 = p4, m34 = 0, m41 = -p5, m42 = -p5, m43 = 0, m44 = p5"   (E3: m21, m22, "m34 = -p5")
    """
    p1, p2, p3, p4, p5 = p
    c2 = float(np.cos(q[1]))
    return [("m11", p1 + p2 * c2), ("m12", p3 + 0.5 * p2 * c2), ("m13", 0.0), ("m14", -p5),
            ("m21", p2 + 0.5 * p2 * c2), ("m22", p2), ("m23", 0.0), ("m34", -p5),
            ("m31", 0.0), ("m32", 0.0), ("m33", p4), ("m34", 0.0),
            ("m41", -p5), ("m42", -p5), ("m43", 0.0), ("m44", p5)]


def coriolis_matrix_eq3(q, v, p) -> np.ndarray:
    """C~(theta, theta') of eq. (3) and the element list after it, as printed:

    "c11 = -p2 cos(th1) dth2, c12 = -0.5 p2 sin(th2) dth2, c21 = 0.5 p2 sin(th2) dth1,
     all other c_ij = 0"   (E4: c11)
    """
    q, v = np.asarray(q, float), np.asarray(v, float)
    p2 = p[1]
    c = np.zeros(np.broadcast_shapes(q.shape, v.shape)[:-1] + (4, 4))
    c[..., 0, 0] = -p2 * np.cos(q[..., 0]) * v[..., 1]
    c[..., 0, 1] = -0.5 * p2 * np.sin(q[..., 1]) * v[..., 1]
    c[..., 1, 0] = 0.5 * p2 * np.sin(q[..., 1]) * v[..., 0]
    return c


def gravity_eq3(p, g_bar) -> np.ndarray:
    """G = (0, 0, p4 g-bar, 0) of eq. (3)."""
    return np.array([0.0, 0.0, p[3] * g_bar, 0.0])


def friction_eq3(v, b) -> np.ndarray:
    """d~ = (b1 dth1, b2 dth2, b3 dth3, b4 dth4) of eq. (3)."""
    return np.asarray(v, float) * np.asarray(b, float)


# ============================================================================ eq. (6)-(7)
def coriolis_vector_eq6(cmat, v) -> np.ndarray:
    """Eq. (6): C~(theta, theta') theta' as the matrix-vector product (printed correctly)."""
    return np.einsum("...ij,...j->...i", cmat, np.asarray(v, float))


def coriolis_array_eq7(cmat, v) -> np.ndarray:
    """The 4x4 array of eq. (7), as printed ("C = (c1 c2 c3 c4)^T = ..."):

    ( c11 dth1  c12 dth2  c13 dth3  c14 dth4 )
    ( c21 dth2  c22 dth2  c23 dth3  c24 dth4 )
    ( c31 dth3  c32 dth2  c33 dth3  c34 dth4 )
    ( c41 dth4  c42 dth2  c43 dth3  c44 dth4 )          (E5)
    """
    c = np.asarray(cmat, float)
    v = np.asarray(v, float)
    # velocity index (1-based) printed next to each c_ij
    vel = np.array([[1, 2, 3, 4], [2, 2, 3, 4], [3, 2, 3, 4], [4, 2, 3, 4]]) - 1
    return c * v[..., vel]


def coriolis_vector_eq7(cmat, v) -> np.ndarray:
    """c_i read from eq. (7) as the sum of row i of the printed array (E5)."""
    return coriolis_array_eq7(cmat, v).sum(axis=-1)


# ======================================================================= eq. (4): cofactors, det, inverse
def _cofactor_parts(a: Idx) -> dict:
    """Each printed subdeterminant of eq. (4) has the shape  "A (P1) - B (P2 + C)(P3)".

    Returned as {ij: (A, P1, B, P2, C, P3)}. The printed text, verbatim:
    """
    return {
        # M11 = m22(m33m44 - m43m34) - m23(m32m44 - m43m34 + m24)(m32m43 - m42m33)
        11: (a[22], a[33] * a[44] - a[43] * a[34], a[23], a[32] * a[44] - a[43] * a[34],
             a[24], a[32] * a[43] - a[42] * a[33]),
        # M12 = m21(m33m44 - m43m34) - m23(m31m44 - m41m34 + m24)(m31m43 - m41m33)
        12: (a[21], a[33] * a[44] - a[43] * a[34], a[23], a[31] * a[44] - a[41] * a[34],
             a[24], a[31] * a[43] - a[41] * a[33]),
        # M13 = m21(m32m44 - m42m34) - m22(m31m44 - m41m34 + m24)(m31m43 - m41m33)
        13: (a[21], a[32] * a[44] - a[42] * a[34], a[22], a[31] * a[44] - a[41] * a[34],
             a[24], a[31] * a[43] - a[41] * a[33]),
        # M14 = m21(m32m43 - m42m33) - m22(m31m43 - m41m33 + m23)(m31m42 - m41m32)
        14: (a[21], a[32] * a[43] - a[42] * a[33], a[22], a[31] * a[43] - a[41] * a[33],
             a[23], a[31] * a[42] - a[41] * a[32]),
        # M21 = m12(m33m44 - m43m34) - m13(m32m44 - m42m34 + m14)(m32m43 - m42m33)
        21: (a[12], a[33] * a[44] - a[43] * a[34], a[13], a[32] * a[44] - a[42] * a[34],
             a[14], a[32] * a[43] - a[42] * a[33]),
        # M22 = m11(m23m24 - m43m44) - m13(m31m44 - m41m14 + m14)(m31m43 - m41m23)
        22: (a[11], a[23] * a[24] - a[43] * a[44], a[13], a[31] * a[44] - a[41] * a[14],
             a[14], a[31] * a[43] - a[41] * a[23]),
        # M23 = m11(m32m44 - m42m44) - m12(m31m44 - m41m34 + m14)(m31m42 - m41m32)
        23: (a[11], a[32] * a[44] - a[42] * a[44], a[12], a[31] * a[44] - a[41] * a[34],
             a[14], a[31] * a[42] - a[41] * a[32]),
        # M24 = m11(m32m43 - m42m33) - m12(m31m43 - m41m33 + m13)(m31m42 - m41m32)
        24: (a[11], a[32] * a[43] - a[42] * a[33], a[12], a[31] * a[43] - a[41] * a[33],
             a[13], a[31] * a[42] - a[41] * a[32]),
        # M31 = m12(m23m44 - m43m24) - m13(m22m44 - m42m24 + m14)(m22m43 - m42m23)
        31: (a[12], a[23] * a[44] - a[43] * a[24], a[13], a[22] * a[44] - a[42] * a[24],
             a[14], a[22] * a[43] - a[42] * a[23]),
        # M32 = m11(m23m44 - m42m24) - m13(m12m44 - m41m24 + m14)(m12m43 - m41m23)
        32: (a[11], a[23] * a[44] - a[42] * a[24], a[13], a[12] * a[44] - a[41] * a[24],
             a[14], a[12] * a[43] - a[41] * a[23]),
        # M33 = m11(m22m44 - m42m24) - m12(m21m44 - m41m24 + m14)(m41m22 - m21m42)
        33: (a[11], a[22] * a[44] - a[42] * a[24], a[12], a[21] * a[44] - a[41] * a[24],
             a[14], a[41] * a[22] - a[21] * a[42]),
        # M34 = m11(m22m43 - m42m23) - m12(m21m43 - m41m23 + m13)(m21m42 - m41m22)
        34: (a[11], a[22] * a[43] - a[42] * a[23], a[12], a[21] * a[43] - a[41] * a[23],
             a[13], a[21] * a[42] - a[41] * a[22]),
        # M41 = m12(m23m34 - m33m24) - m13(m22m34 - m32m23 + m14)(m22m33 - m32m23)
        41: (a[12], a[23] * a[34] - a[33] * a[24], a[13], a[22] * a[34] - a[32] * a[23],
             a[14], a[22] * a[33] - a[32] * a[23]),
        # M42 = m11(m22m43 - m33m42) - m31(m12m43 - m13m44 + m41)(m12m33 - m31m32)
        42: (a[11], a[22] * a[43] - a[33] * a[42], a[31], a[12] * a[43] - a[13] * a[44],
             a[41], a[12] * a[33] - a[31] * a[32]),
        # M43 = m11(m22m34 - m32m24) - m12(m21m34 - m31m24 + m14)(m21m32 - m31m22)
        43: (a[11], a[22] * a[34] - a[32] * a[24], a[12], a[21] * a[34] - a[31] * a[24],
             a[14], a[21] * a[32] - a[31] * a[22]),
        # M44 = m11(m22m33 - m32m23) - m12(m21m33 - m31m23 + m13)(m21m32 - m31m22)
        44: (a[11], a[22] * a[33] - a[32] * a[23], a[12], a[21] * a[33] - a[31] * a[23],
             a[13], a[21] * a[32] - a[31] * a[22]),
    }


def cofactors_eq4(m, literal: bool = False) -> np.ndarray:
    """The subdeterminants M11..M44 listed under eq. (4) (E6).

    Args:
        m: the 4x4 matrix (..., 4, 4).
        literal: ``False`` reads each printed "A(P1) - B(P2 + C)(P3)" with the
            parenthesis slip repaired, A P1 - B P2 + C P3 (a first-row Laplace
            expansion); ``True`` evaluates it exactly as typeset, A P1 - B (P2 + C) P3.

    Returns:
        cof with cof[..., i-1, j-1] = M_ij as printed.
    """
    a = Idx(m)
    out = np.zeros(a.m.shape)
    for ij, (ca, p1, cb, p2, cc, p3) in _cofactor_parts(a).items():
        i, j = divmod(ij, 10)
        out[..., i - 1, j - 1] = ca * p1 - cb * (p2 + cc) * p3 if literal else ca * p1 - cb * p2 + cc * p3
    return out


def det_eq4(m, cof) -> np.ndarray:
    """"det M = m11 M11 - m12 M12 + m13 M13 - m14 M14" (after eq. 4; printed correctly)."""
    a, c = Idx(m), Idx(cof)
    return a[11] * c[11] - a[12] * c[12] + a[13] * c[13] - a[14] * c[14]


#: eq. (4)/(9): entry (r, s) of det(M) M^-1 is sign * M_ij; printed as
#:  ( M11 -M21  M31 -M41 ; -M12  M22 -M32  M42 ; M13 -M23  M33 -M43 ; -M14  M24 -M34  M44 )
INVERSE_EQ4 = {
    (1, 1): (+1, 11), (1, 2): (-1, 21), (1, 3): (+1, 31), (1, 4): (-1, 41),
    (2, 1): (-1, 12), (2, 2): (+1, 22), (2, 3): (-1, 32), (2, 4): (+1, 42),
    (3, 1): (+1, 13), (3, 2): (-1, 23), (3, 3): (+1, 33), (3, 4): (-1, 43),
    (4, 1): (-1, 14), (4, 2): (+1, 24), (4, 3): (-1, 34), (4, 4): (+1, 44),
}
#: eq. (9) prints the same arrangement as eq. (4).
INVERSE_EQ9 = dict(INVERSE_EQ4)
#: eq. (10), second term: as eq. (4) except entry (3, 4), printed "-M34/det M"  (E7).
INPUT_MATRIX_EQ10 = dict(INVERSE_EQ4)
INPUT_MATRIX_EQ10[(3, 4)] = (-1, 34)
#: g_ij(x) of the function list after eq. (11), rows 2, 4, 6, 8 (printed "g64 = -M43/det M").
G_LIST = {(2 * r, s): v for (r, s), v in INVERSE_EQ4.items()}


def arrange(table: dict, cof, det) -> np.ndarray:
    """The 4x4 matrix (1/det M)(sign * M_ij) laid out as in ``table``."""
    c = Idx(cof)
    det = np.asarray(det, float)
    out = np.zeros(np.shape(cof))
    for (r, s), (sign, ij) in table.items():
        out[..., r - 1, s - 1] = sign * c[ij] / det
    return out


def inverse_eq4(cof, det) -> np.ndarray:
    """N^-1 of eq. (4) (printed "N^{-1}" for M^-1)."""
    return arrange(INVERSE_EQ4, cof, det)


def input_matrix_eq10(cof, det) -> np.ndarray:
    """The matrix multiplying u in eq. (10), entry (3,4) printed "-M34/det M" (E7)."""
    return arrange(INPUT_MATRIX_EQ10, cof, det)


#: numerators of eq. (10) / f2, f4, f6, f8 of the function list: sign * M_ij * (c_j + g_j + d_j)
F_NUM = {
    2: ((-1, 11), (+1, 21), (-1, 31), (+1, 41)),
    4: ((+1, 12), (-1, 22), (+1, 32), (-1, 42)),
    6: ((-1, 13), (+1, 23), (-1, 33), (+1, 43)),
    8: ((+1, 14), (-1, 24), (+1, 34), (-1, 44)),
}


def f_num_list(k: int, cof, h) -> np.ndarray:
    """f_{k,num} of the function list / eq. (10): sum_j sign_j M_{..}(c_j + g_j + d_j), h = c + g + d."""
    c = Idx(cof)
    h = np.asarray(h, float)
    return sum(s * c[ij] * h[..., j] for j, (s, ij) in enumerate(F_NUM[k]))


def f_num_section32(k: int, cof, c, g, d) -> np.ndarray:
    """f_{k,num} as restated in section 3.2 (before eqs. 21, 24, 27, 30):

    "f_{2,num} = -M11(c1 + g1 + d + 1) + M21(c2 + g2 + d2) - M31(...) + M41(...)", and the
    same "d + 1" in f_{4,num}, f_{6,num}, f_{8,num} (E11). The printed "d + 1" is read as
    d1 + 1 (the only evaluable reading).
    """
    cf = Idx(cof)
    c, g, d = (np.asarray(a, float) for a in (c, g, d))
    brackets = [c[..., 0] + g[..., 0] + d[..., 0] + 1.0]
    brackets += [c[..., j] + g[..., j] + d[..., j] for j in (1, 2, 3)]
    return sum(s * cf[ij] * brackets[j] for j, (s, ij) in enumerate(F_NUM[k]))


# ============================================================================ eq. (21), (24), (27), (30)
#: Each line of the printed dfnum/dx_i: (operator ending the previous line, operator opening
#: this line, M_ij, sign printed before the second term "M_ij (dc_j + dg_j + dd_j)").
#: ("//" marks a printed line break; h_j = c_j + g_j + d_j, dh_j its derivative):
#: Eq. (21): - dM11 h1 - M11 dh1 + // + dM21 h2 + M21 dh2 - // - dM31 h3 - M31 dh3 + // + dM41 h4 + M41 dh4
#: Eq. (24):   dM12 h1 + M12 dh1 + // - dM22 h2 - M22 dh2 - // + dM32 h3 + M32 dh3 - // - dM42 h4 - M42 dh4
#: Eq. (27): - dM13 h1 - M13 dh1 + // + dM23 h2 + M23 dh2 - // - dM33 h3 - M33 dh3 + // + dM43 h4 + M43 dh4
#: Eq. (30):   dM14 h1 + M14 dh1 + // - dM24 h2 - M24 dh2 - // + dM34 h3 + M34 dh3 - // - dM44 h4 - M44 dh4
DFNUM_LINES = {
    21: ((+1, -1, 11, -1), (+1, +1, 21, +1), (-1, -1, 31, -1), (+1, +1, 41, +1)),
    24: ((+1, +1, 12, +1), (+1, -1, 22, -1), (-1, +1, 32, +1), (-1, -1, 42, -1)),
    27: ((+1, -1, 13, -1), (+1, +1, 23, +1), (-1, -1, 33, -1), (+1, +1, 43, +1)),
    30: ((+1, +1, 14, +1), (+1, -1, 24, -1), (-1, +1, 34, +1), (-1, -1, 44, -1)),
}


def dfnum_printed(eq: int, cof, dcof, h, dh, reading: str = "line_start") -> np.ndarray:
    """d f_{k,num} / dx_i of eq. (21), (24), (27) or (30) (E11).

    The paper repeats the operator at a line break ("a - // - b" for a - b; eqs. 21, 27,
    33-48). In eqs. (24) and (30) two breaks carry different operators ("+ // -" and
    "- // +"), so the reading matters.

    Args:
        eq: 21, 24, 27 or 30.
        cof, dcof: M_ij and dM_ij/dx_i (..., 4, 4).
        h, dh: c + g + d and its derivative (..., 4).
        reading: "line_start" takes the operator opening each line, "line_end" the one
            closing the previous line, "product" multiplies the two (what the typeset
            expression means if the break is ignored).
    """
    c, dc = Idx(cof), Idx(dcof)
    h, dh = np.asarray(h, float), np.asarray(dh, float)
    total = 0.0
    for j, (trail, lead, ij, second) in enumerate(DFNUM_LINES[eq]):
        if j == 0:
            first = lead
        else:
            first = {"line_start": lead, "line_end": trail, "product": trail * lead}[reading]
        total = total + first * dc[ij] * h[..., j] + second * c[ij] * dh[..., j]
    return total


def quotient_eq23(num, dnum, den, dden) -> np.ndarray:
    """Eq. (23)/(26)/(29)/(32): (dnum den - num dden) / det M^2."""
    return (dnum * den - num * dden) / den**2


# ============================================================================ grad_x g_i (section 3.2)
#: d g_rs / dx_i printed as (sign dM_ij det M - sign M_ij d det M) / det M^2; {(r, s): (sign, ij)}.
#: "Sixth row of grad_x g4: dg64/dx_i = (-dM33/dx_i det M + M33 d det M/dx_i) / det M^2"  (E10)
DG_PRINTED = {
    (2, 1): (+1, 11), (4, 1): (-1, 12), (6, 1): (+1, 13), (8, 1): (-1, 14),
    (2, 2): (-1, 21), (4, 2): (+1, 22), (6, 2): (-1, 23), (8, 2): (+1, 24),
    (2, 3): (+1, 31), (4, 3): (-1, 32), (6, 3): (+1, 33), (8, 3): (-1, 34),
    (2, 4): (-1, 41), (4, 4): (+1, 42), (6, 4): (-1, 33), (8, 4): (+1, 44),
}


def dg_printed(cof, dcof, det, ddet) -> np.ndarray:
    """The 8x4 array dg_rs/dx_i of section 3.2 (odd rows printed 0)."""
    c, dc = Idx(cof), Idx(dcof)
    out = np.zeros(np.shape(cof)[:-2] + (8, 4))
    for (r, s), (sign, ij) in DG_PRINTED.items():
        out[..., r - 1, s - 1] = sign * (dc[ij] * det - c[ij] * ddet) / det**2
    return out


# ============================================================================ eq. (33)-(48)
def dcofactor_lines_eq33_48(m, dm) -> dict:
    """The printed derivatives dM_ij/dx_i of eqs. (33)-(48) (E9), verbatim, line by line.

    Each printed derivative has six lines (the product rule on a three-term expansion);
    line k is returned with the operator printed in front of it.

    Args:
        m: the matrix (..., 4, 4); dm: its derivative with respect to one x_i.
    Returns:
        {ij: (line1, ..., line6)}; dM_ij/dx_i as printed is their sum.
    """
    a, d = Idx(m), Idx(dm)
    out = {}
    # (33)
    out[11] = (d[22] * (a[33] * a[44] - a[43] * a[34]),
               a[22] * (d[33] * a[44] + a[33] * d[44] - d[43] * a[34] - a[43] * d[34]),
               -d[23] * (a[32] * a[44] - a[42] * a[34]),
               -a[23] * (d[33] * a[44] + a[32] * d[44] - d[42] * a[34] - a[42] * d[34]),
               d[24] * (a[32] * a[43] - a[42] * a[33]),
               a[24] * (d[32] * a[43] + a[32] * d[43] - d[42] * a[33] - a[42] * d[33]))
    # (34)
    out[12] = (d[21] * (a[33] * a[44] - a[43] * a[34]),
               a[21] * (d[13] * a[44] + a[13] * d[44] - d[43] * a[34] - a[43] * d[34]),
               -d[23] * (a[31] * a[44] - a[41] * a[34]),
               -a[23] * (d[31] * a[44] + a[31] * d[44] - d[41] * a[34] - a[41] * d[34]),
               d[24] * (a[31] * a[43] - a[41] * a[33]),
               a[24] * (d[31] * a[43] + a[31] * d[43] - d[41] * a[33] - a[41] * d[33]))
    # (35)
    out[13] = (d[21] * (a[32] * a[44] - a[42] * a[34]),
               a[21] * (d[32] * a[44] + a[32] * d[44] - d[43] * a[34] - a[43] * d[34]),
               -d[23] * (a[31] * a[44] - a[41] * a[34]),
               -a[23] * (d[31] * a[44] + a[31] * d[44] - d[41] * a[34] - a[41] * d[34]),
               d[24] * (a[31] * a[42] - a[41] * a[32]),
               a[24] * (d[31] * a[42] + a[31] * d[42] - d[41] * a[32] - a[41] * d[32]))
    # (36)
    out[14] = (d[21] * (a[32] * a[43] - a[42] * a[33]),
               a[21] * (d[32] * a[43] + a[32] * d[43] - d[44] * a[33] - a[42] * d[32]),
               -d[22] * (a[31] * a[43] - a[41] * a[33]),
               -a[22] * (d[31] * a[43] + a[31] * d[43] - d[33] * a[33] - a[41] * d[33]),
               d[23] * (a[31] * a[42] - a[41] * a[32]),
               a[23] * (d[31] * a[42] + a[31] * d[42] - d[41] * a[32] - a[41] * d[32]))
    # (37)
    out[21] = (d[12] * (a[33] * a[44] - a[43] * a[34]),
               a[12] * (d[33] * a[44] + a[33] * d[44] - d[43] * a[33] - a[43] * d[34]),
               -d[13] * (a[32] * a[44] - a[42] * a[34]),
               -a[13] * (d[32] * a[44] + a[32] * d[44] - d[42] * a[34] - a[42] * d[34]),
               d[14] * (a[32] * a[43] - a[42] * a[33]),
               a[14] * (d[32] * a[43] + a[32] * d[43] - d[42] * a[33] - a[42] * d[33]))
    # (38)
    out[22] = (d[11] * (a[23] * a[24] - a[43] * a[44]),
               a[11] * (d[23] * a[24] + a[23] * d[24] - d[43] * a[44] - a[43] * d[44]),
               -d[13] * (a[31] * a[44] - a[41] * a[24]),
               -a[13] * (d[31] * a[44] + a[31] * d[44] - d[41] * a[24] - a[41] * d[24]),
               d[14] * (a[31] * a[43] - a[41] * a[23]),
               a[14] * (d[31] * a[43] + a[31] * d[43] - d[41] * a[23] - a[41] * d[23]))
    # (39)
    out[23] = (d[11] * (a[32] * a[44] - a[42] * a[34]),
               a[11] * (d[32] * a[44] + a[32] * d[44] - d[42] * a[34] - a[42] * d[34]),
               -d[12] * (a[31] * a[43] - a[41] * a[33]),
               -a[12] * (d[31] * a[43] + a[31] * d[43] - d[41] * a[33] - a[41] * d[33]),
               d[14] * (a[31] * a[42] - a[41] * a[32]),
               a[14] * (d[31] * a[42] + a[31] * d[42] - d[41] * a[32] - a[41] * d[32]))
    # (40)
    out[24] = (d[11] * (a[32] * a[43] - a[42] * a[33]),
               a[11] * (d[32] * a[43] + a[32] * d[43] - d[42] * a[33] - a[42] * d[33]),
               -d[12] * (a[31] * a[43] - a[41] * a[33]),
               -a[12] * (d[31] * a[43] + a[31] * d[43] - d[41] * a[33] - a[41] * d[33]),
               d[13] * (a[31] * a[42] - a[41] * a[22]),
               a[13] * (d[31] * a[42] + a[31] * d[42] - d[41] * a[22] - a[41] * d[22]))
    # (41)
    out[31] = (d[12] * (a[23] * a[44] - a[43] * a[24]),
               a[12] * (d[23] * a[44] + a[23] * d[44] - d[43] * a[24] - a[43] * d[24]),
               -d[13] * (a[22] * a[44] - a[42] * a[24]),
               -a[13] * (d[22] * a[44] + a[22] * d[44] - d[42] * a[24] - a[42] * d[24]),
               d[14] * (a[22] * a[43] - a[42] * a[23]),
               a[14] * (d[22] * a[43] + a[22] * d[43] - d[42] * a[23] - a[42] * d[23]))
    # (42)
    out[32] = (d[11] * (a[23] * a[44] - a[42] * a[24]),
               a[11] * (d[23] * a[44] + a[23] * d[44] - d[42] * a[24] - a[42] * d[24]),
               -d[13] * (a[12] * a[44] - a[41] * a[24]),
               -a[13] * (d[12] * a[44] + a[12] * d[44] - d[41] * a[24] - a[41] * d[24]),
               d[14] * (a[12] * a[43] - a[41] * a[23]),
               a[14] * (d[12] * a[43] + a[12] * d[43] - d[41] * a[23] - a[41] * d[23]))
    # (43)
    out[33] = (d[11] * (a[22] * a[44] - a[42] * a[24]),
               a[11] * (d[22] * a[44] + a[22] * d[44] - d[42] * a[24] - a[42] * d[24]),
               -d[12] * (a[21] * a[44] - a[41] * a[24]),
               -a[12] * (d[21] * a[44] + a[21] * d[44] - d[41] * a[24] - a[41] * d[24]),
               d[14] * (a[41] * a[22] - a[21] * a[42]),
               a[14] * (d[41] * a[22] + a[41] * d[22] - d[21] * a[42] - a[21] * d[42]))
    # (44)
    out[34] = (d[11] * (a[22] * a[43] - a[42] * a[23]),
               a[11] * (d[22] * a[43] + a[22] * d[43] - d[42] * a[23] - a[42] * d[23]),
               -d[12] * (a[21] * a[43] - a[41] * a[23]),
               -a[12] * (d[21] * a[43] + a[21] * d[43] - d[41] * a[23] - a[41] * d[23]),
               d[13] * (a[21] * a[42] - a[41] * a[22]),
               a[13] * (d[22] * a[42] + a[22] * d[42] - d[41] * a[22] - a[41] * d[22]))
    # (45)
    out[41] = (d[12] * (a[22] * a[34] - a[33] * a[24]),
               a[12] * (d[22] * a[34] + a[22] * d[34] - d[33] * a[24] - a[33] * d[24]),
               -d[13] * (a[23] * a[34] - a[32] * a[23]),
               -a[13] * (d[22] * a[34] + a[22] * d[34] - d[32] * a[23] - a[32] * d[23]),
               d[14] * (a[22] * a[33] - a[32] * a[23]),
               a[14] * (d[22] * a[33] + a[22] * d[33] - d[32] * a[23] - a[32] * d[23]))
    # (46)
    out[42] = (d[11] * (a[32] * a[43] - a[33] * a[42]),
               a[11] * (d[32] * a[43] + a[32] * d[42] - d[33] * a[42] - a[33] * d[42]),
               -d[31] * (a[12] * a[43] - a[13] * a[42]),
               -a[31] * (d[12] * a[43] + a[12] * d[43] - d[13] * a[42] - a[13] * d[42]),
               d[41] * (a[12] * a[33] - a[13] * a[32]),
               a[41] * (d[12] * a[33] + a[12] * d[33] - d[13] * a[32] - a[13] * d[32]))
    # (47)
    out[43] = (d[11] * (a[22] * a[34] - a[32] * a[24]),
               a[11] * (d[22] * a[34] + a[22] * d[34] - d[32] * a[24] - a[32] * d[24]),
               -d[12] * (a[21] * a[34] - a[31] * a[24]),
               -a[12] * (d[21] * a[34] + a[21] * d[34] - d[31] * a[24] - a[31] * d[24]),
               d[14] * (a[21] * a[32] - a[31] * a[22]),
               a[14] * (d[21] * a[32] + a[21] * d[32] - d[31] * a[22] - a[31] * d[22]))
    # (48)
    out[44] = (d[22] * (a[22] * a[33] - a[32] * a[23]),
               a[11] * (d[22] * a[33] + a[22] * d[33] - d[32] * a[23] - a[32] * d[23]),
               -d[12] * (a[22] * a[33] - a[31] * a[23]),
               -a[12] * (d[22] * a[33] + a[23] * d[33] - d[31] * a[23] - a[31] * d[23]),
               d[13] * (a[21] * a[32] - a[31] * a[22]),
               a[13] * (d[21] * a[32] + a[21] * d[32] - d[31] * a[22] - a[31] * d[22]))
    return out


def dcofactors_eq33_48(m, dm) -> np.ndarray:
    """dcof[..., i-1, j-1] = dM_ij/dx_i as printed in eqs. (33)-(48) (E9)."""
    res = np.zeros(np.broadcast_shapes(np.shape(m), np.shape(dm)))
    for ij, terms in dcofactor_lines_eq33_48(m, dm).items():
        i, j = divmod(ij, 10)
        res[..., i - 1, j - 1] = sum(terms)
    return res


def ddet_eq49(m, dm, cof, dcof) -> np.ndarray:
    """Eq. (49): d det M/dx_i = dm11 M11 + m11 dM11 - dm12 M12 - m12 dM12
    + dm13 M13 + m13 dM13 - dm14 M14 - m14 dM14 (printed correctly)."""
    a, d, c, dc = Idx(m), Idx(dm), Idx(cof), Idx(dcof)
    return (d[11] * c[11] + a[11] * dc[11] - d[12] * c[12] - a[12] * dc[12]
            + d[13] * c[13] + a[13] * dc[13] - d[14] * c[14] - a[14] * dc[14])


# ======================================================================= section 3.2: element derivatives
def m12_section32(x, p) -> np.ndarray:
    """"m12 = m21 = p3 + 0.5 p2 sin(x3) x4"  (E8)."""
    x = np.asarray(x, float)
    return p[2] + 0.5 * p[1] * np.sin(x[..., 2]) * x[..., 3]


def m22_section32(p) -> float:
    """"m22 = p2"  (E8, repeating E3)."""
    return p[1]


def dmass_section32(x, p) -> np.ndarray:
    """dm_ij/dx_k as printed after eq. (49), shape (..., 4, 4, 8) (E8):

    "dm11/dx3 = -p2 sin(x3)";
    "dm12/dx3 = dm21/dx3 = 0.5 p2 cos(x3) x4, dm12/dx4 = dm21/dx4 = 0.5 p2 sin(x3)";
    every other printed element derivative is 0.
    """
    x = np.asarray(x, float)
    p2 = p[1]
    out = np.zeros(x.shape[:-1] + (4, 4, 8))
    out[..., 0, 0, 2] = -p2 * np.sin(x[..., 2])
    out[..., 0, 1, 2] = out[..., 1, 0, 2] = 0.5 * p2 * np.cos(x[..., 2]) * x[..., 3]
    out[..., 0, 1, 3] = out[..., 1, 0, 3] = 0.5 * p2 * np.sin(x[..., 2])
    return out


def c11_section32(x, p) -> np.ndarray:
    """"c11 = -p2 sin(x1) x4"  (E4)."""
    x = np.asarray(x, float)
    return -p[1] * np.sin(x[..., 0]) * x[..., 3]


def dcoriolis_section32(x, p) -> np.ndarray:
    """dc_ij/dx_k as printed at the end of section 3.2, shape (..., 4, 4, 8):

    "dc11/dx1 = -p2 cos(x1) x4, dc11/dx2 = 0, dc11/dx3 = 0, dc11/dx4 = -o2 sin(x1), ..."
        (E4; the "o2" is read as p2)
    "dc12/dx3 = -0.5 p2 cos(x3) x4, dc12/dx4 = -0.5 p2 sin(x3)";
    "dc21/dx2 = 0.5 p2 sin(x3), dc21/dx3 = 0.5 p2 cos(x3) x2"; all others 0.
    """
    x = np.asarray(x, float)
    p2 = p[1]
    out = np.zeros(x.shape[:-1] + (4, 4, 8))
    out[..., 0, 0, 0] = -p2 * np.cos(x[..., 0]) * x[..., 3]
    out[..., 0, 0, 3] = -p2 * np.sin(x[..., 0])
    out[..., 0, 1, 2] = -0.5 * p2 * np.cos(x[..., 2]) * x[..., 3]
    out[..., 0, 1, 3] = -0.5 * p2 * np.sin(x[..., 2])
    out[..., 1, 0, 1] = 0.5 * p2 * np.sin(x[..., 2])
    out[..., 1, 0, 2] = 0.5 * p2 * np.cos(x[..., 2]) * x[..., 1]
    return out


# ============================================================================ eq. (50)-(70)
def dcoriolis_vector_eq51_70(cmat, dc, x) -> np.ndarray:
    """dc_i/dx_k of eqs. (51)-(70), shape (..., 4, 8).

    For k odd (51, 56, 61, 66): sum_j dc_ij/dx_k v_j. For k = 2, 4, 6, 8 (52-55, 57-60,
    62-65, 67-70): the same sum plus c_{i,k/2}. Eqs. (64) and (69) print
    "dc3/dx6 = dc3/dx6 x2 + dc32/dx6 x4 + ..." and "dc4/dx6 = dc4/dx6 x2 + ..." (E12):
    taken literally they are implicit equations, solved here for dc_i/dx6.

    Args:
        cmat: c_ij (..., 4, 4); dc: dc_ij/dx_k (..., 4, 4, 8); x: the state (..., 8).
    """
    x = np.asarray(x, float)
    v = x[..., 1::2]
    out = np.einsum("...ijk,...j->...ik", dc, v)
    for k in range(4):
        out[..., :, 2 * k + 1] += cmat[..., :, k]
    for i in (2, 3):  # rows c3, c4 at x6: (dc_i/dx6)(1 - x2) = rest
        rest = out[..., i, 5] - dc[..., i, 0, 5] * v[..., 0]
        out[..., i, 5] = rest / (1.0 - v[..., 0])
    return out


# ============================================================================ eq. (18)-(20)
def taylor_remainder_eq19(a, b, x_star, u_star, f_star) -> np.ndarray:
    """The known part of d~ in eq. (19)-(20): "d~ = -A x* + f(x*) + g(x*) u* + d~1"
    with B = g(x*); returns -A x* + f(x*) + B u*  (E13)."""
    return -a @ np.asarray(x_star, float) + np.asarray(f_star, float) + b @ np.asarray(u_star, float)
