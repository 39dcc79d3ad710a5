"""The one place where the controllers' bandwidth is set, and how each gain is derived from it.

Every controller in the registry is tuned to the same closed loop at mid-range (the middle of
the joint ranges, at rest): per joint a pair of poles of natural frequency ``WN`` and damping
``ZETA``, measured on the gain actually applied (:func:`joint_modes`; tests/test_tuning.py
checks every controller):

* computed torque: Kp = WN^2, Kd = 2 ZETA WN (e'' + Kd e' + Kp e = 0 on the matched model);
* flatness in successive loops (eq. 114-115, corrected): (s + K1)(s + K2) = s^2 + 2 ZETA WN s
  + WN^2, i.e. K1 = K2 = WN for ZETA = 1;
* PD + gravity: Kp = WN^2 M, Kd = 2 ZETA WN M - diag(b) with M = M(q_mid) (matrix gains: the
  diagonal alone leaves modes at 1 and 32 rad/s through M^-1's coupling), b the friction the
  PD does not cancel;
* LQR (fixed gain at mid-range): the H-infinity design below with rho = LQR_RHO (the
  disturbance term 1/rho^2 = 1e-8 vanishes), Q fitted to (WN, ZETA) the same way;
* H-infinity (the consistent Riccati equation, ERRATA E26): R(q) = M(q)^-T M(q)^-1 scheduled
  every period, so B R^-1 B^T = E E^T (the velocity rows) and K = M(q) E^T P; Q = diag(q_p, q_v)
  per joint fitted so that A - B K at mid-range has (WN, ZETA) per joint, for rho = 1.2 x the
  smallest rho feasible at every operating point along the eight setpoint references (the
  paper's rule, section 7: the smallest feasible rho, here with a stated margin and where the
  loop operates, not only at rest). The fit is expensive (an envelope of ~1600 operating
  points); for the packaged URDF it is stored in ``data/hinf_tuning.json`` (regenerate with
  ``scara-drake tune --write``); another URDF is fitted at mid-range when its controller is
  built, with rho = the packaged ratio envelope/mid-range times its own rho_min at mid-range.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from scara_drake.base.errors import ConfigError, RiccatiError
from scara_drake.base.io import atomic_write_text
from scara_drake.base.state import POSITION_INDICES, VELOCITY_INDICES, join
from scara_drake.control.riccati import hinf_gain, min_feasible_rho, solve_hinf_riccati
from scara_drake.robot.plant import default_urdf_path
from scara_drake.robot.reference import setpoint, setpoint_names

#: closed-loop natural frequency [rad/s] and damping of every joint at mid-range
WN = 10.0
ZETA = 1.0
#: the input factor of the consistent Riccati equation (ERRATA E26); the printed one is 2
CONSISTENT = 1.0
#: rho = RHO_MARGIN x the smallest rho feasible along the references
RHO_MARGIN = 1.2
#: rho of the LQR baseline's design: 1 / rho^2 = 1e-8, no disturbance term to speak of
LQR_RHO = 1e4
#: the operating points of the rho envelope: the eight setpoint tests, every ENVELOPE_DT seconds
ENVELOPE_DT = 0.05
TUNING_FILE = Path(__file__).resolve().parents[1] / "data" / "hinf_tuning.json"


# ---------------------------------------------------------------------- the simple gains
def computed_torque_gains(wn: float = WN, zeta: float = ZETA):
    """(Kp, Kd) [1/s^2, 1/s] of e'' + Kd e' + Kp e = 0."""
    return wn**2, 2.0 * zeta * wn


def flatness_gains(wn: float = WN, zeta: float = ZETA):
    """(K1, K2) [1/s] of the two loops: the roots of s^2 + 2 zeta wn s + wn^2 (zeta >= 1)."""
    if zeta < 1.0:
        raise ConfigError(f"zeta = {zeta}: the flatness loops have real gains K1, K2 only for zeta >= 1")
    root = wn * np.sqrt(zeta**2 - 1.0)
    return zeta * wn - root, zeta * wn + root


def pd_gains(model, wn: float = WN, zeta: float = ZETA):
    """(Kp, Kd) 4 x 4 of the PD: Kp = wn^2 M, Kd = 2 zeta wn M - diag(b) with M = M(q_mid), so
    that at mid-range at rest the closed loop M e'' + (Kd + b) e' + Kp e = 0 is
    e'' + 2 zeta wn e' + wn^2 e = 0 for every joint (the friction it leaves in place counted in
    the damping). Decentralized gains (the diagonal alone) cannot do this: through M^-1's
    off-diagonal terms they leave a mode at 1.0 rad/s and another at 32 rad/s."""
    M = model.mass_matrix(model.params.q_mid)
    M = 0.5 * (M + M.T)
    kd = 2.0 * zeta * wn * M - np.diag(np.asarray(model.params.b, dtype=float))
    if np.linalg.eigvalsh(kd).min() <= 0:
        raise ConfigError(f"PD: the friction {model.params.b} alone damps more than zeta = {zeta} asks")
    return wn**2 * M, kd


def acceleration_weight(model, q=None) -> np.ndarray:
    """R = M(q)^-T M(q)^-1 (default q: mid-range): B R^-1 B^T = E E^T, every joint the same
    normalized double integrator."""
    minv = model.mass_matrix_inverse(model.params.q_mid if q is None else q)
    R = minv.T @ minv
    return 0.5 * (R + R.T)


# ---------------------------------------------------------------------- measuring a loop
def mid_range_point(model):
    """(x, u): mid-range joints at rest, with the torque that holds them there."""
    q = model.params.q_mid
    return join(q, np.zeros(4)), model.inverse_dynamics(q, np.zeros(4), np.zeros(4))


def joint_modes(Acl) -> list:
    """Per joint (wn, zeta, coupling) of a closed loop Acl (8 x 8, paper order).

    Joint j's velocity row reads v_j' = a_q q_j + a_v v_j + (terms of the other joints), so its
    own pair is s^2 - a_v s - a_q: wn = sqrt(-a_q), zeta = -a_v / (2 wn); ``coupling`` is the
    largest entry of the other joints in that row over |a_q|. (The eigenvalues are nearly
    repeated when every joint is tuned alike, so assigning them to joints is ill-posed.)"""
    out = []
    for j in range(4):
        row = np.asarray(Acl)[VELOCITY_INDICES[j]]
        a_q, a_v = row[POSITION_INDICES[j]], row[VELOCITY_INDICES[j]]
        wn = float(np.sqrt(max(-a_q, 0.0)))
        others = np.delete(row, [POSITION_INDICES[j], VELOCITY_INDICES[j]])
        out.append((wn, float(-a_v / (2 * wn)) if wn > 0 else float("nan"),
                    float(np.abs(others).max() / max(abs(a_q), 1e-300))))
    return out


# ---------------------------------------------------------------------- the H-inf design
@dataclass(frozen=True)
class HinfTuning:
    """The H-infinity controller's weights (consistent Riccati equation, scheduled R, L = I),
    and the LQR baseline's (the same design at rho = LQR_RHO)."""

    Q: tuple               # diag(q_p1, q_v1, ..., q_p4, q_v4)
    rho: float
    rho_min_mid: float     # the smallest feasible rho at mid-range, at rest
    rho_envelope: float    # ... at every operating point along the references
    margin: float
    wn: float
    zeta: float
    urdf_sha256: str
    lqr_Q: tuple = ()      # the LQR's Q for the same (wn, zeta)
    source: str = "fitted"
    #: other bandwidths' fits of the same URDF: str(wn) -> {"Q": [...], "rho": ...}
    fits: dict = field(default_factory=dict)

    @property
    def Q_matrix(self) -> np.ndarray:  # noqa: N802 - the paper's symbol
        return np.diag(np.asarray(self.Q, dtype=float))


def urdf_digest(urdf=None) -> str:
    return hashlib.sha256(Path(urdf or default_urdf_path()).read_bytes()).hexdigest()


def hinf_design(model, Q, rho, x=None, u=None):
    """(A, B, P, K, A - B K) of the acceleration-normalized design at (x, u) (default: mid-range):
    the Riccati equation on (A, E) with R = I, K = E^T P (the acceleration gain; the torque is
    M(q) K e)."""
    if x is None:
        x, u = mid_range_point(model)
    A, B = model.jacobians(x, u)
    E = np.zeros((8, 4))
    E[VELOCITY_INDICES, np.arange(4)] = 1.0
    P = solve_hinf_riccati(A, E, Q, np.eye(4), rho, input_factor=CONSISTENT)
    K = hinf_gain(E, np.eye(4), P)
    return A, B, P, K, A - E @ K


def rho_min_at(model, Q, x, u, rtol: float = 2e-3) -> float:
    A, _ = model.jacobians(x, u)
    E = np.zeros((8, 4))
    E[VELOCITY_INDICES, np.arange(4)] = 1.0
    return min_feasible_rho(A, E, Q, np.eye(4), rtol=rtol, input_factor=CONSISTENT)


def fit_hinf_weights(model, rho: float, wn: float = WN, zeta: float = ZETA, z0=None):
    """Q = diag(q_p, q_v) per joint such that A - B K at mid-range has (wn, zeta) per joint
    (:func:`joint_modes`) at this rho; returns (Q diagonal, worst residual)."""
    import scipy.optimize as so  # here, not at import: every controller imports this module, and
    # scipy.optimize is ~25 MiB and ~0.4 s that only a re-tuning needs

    def build(z):
        Q = np.diag(np.ravel(np.column_stack([np.exp(z[:4]), np.exp(z[4:])])))
        return Q, hinf_design(model, Q, rho)[4]

    def residual(z):
        try:
            _, Acl = build(z)
        except RiccatiError:
            return np.full(8, 1e3)
        modes = joint_modes(Acl)
        return np.concatenate([[np.log(m[0] / wn) for m in modes], [m[1] - zeta for m in modes]])

    z0 = np.log(np.concatenate([np.full(4, wn**4), np.full(4, 2 * wn**2)])) if z0 is None else z0
    sol = so.least_squares(residual, z0, diff_step=1e-4, xtol=1e-12, ftol=1e-12)
    Q, _ = build(sol.x)
    return np.diag(Q), float(np.abs(sol.fun).max()), sol.x


def envelope_points(model, dt: float = ENVELOPE_DT):
    """(x, u) along the eight setpoint references every dt seconds (inverse-dynamics torque)."""
    points = []
    for name in setpoint_names():
        trajectory = setpoint(name)
        t = np.arange(0.0, trajectory.duration or 10.0, dt)
        q, qd, qdd = trajectory.evaluate(t)
        points += [(join(q[k], qd[k]), model.inverse_dynamics(q[k], qd[k], qdd[k])) for k in range(len(t))]
    return points


def tune_hinf(model, wn: float = WN, zeta: float = ZETA, margin: float = RHO_MARGIN, iterations: int = 5,
              log=None) -> HinfTuning:
    """The full fit: rho = margin x the envelope of rho_min along the references, Q fitted at
    that rho; iterated because the envelope depends on Q (converges in 3-4 rounds)."""
    points = envelope_points(model)
    x_mid, u_mid = mid_range_point(model)
    Q, z, rho = np.diag([wn**4, 2 * wn**2] * 4), None, None
    for _ in range(iterations):
        envelope = max(rho_min_at(model, Q, x, u) for x, u in points)
        new_rho = margin * envelope
        if log:
            log(f"rho envelope {envelope:.4g} -> rho {new_rho:.4g}")
        if rho is not None and abs(new_rho / rho - 1.0) < 2e-3:
            rho = new_rho
            break
        rho = new_rho
        q_diag, err, z = fit_hinf_weights(model, rho, wn, zeta, z)
        Q = np.diag(q_diag)
        if log:
            log(f"Q = {np.round(q_diag, 3).tolist()} (fit residual {err:.2e})")
    lqr_q, _, _ = fit_hinf_weights(model, LQR_RHO, wn, zeta)
    return HinfTuning(Q=tuple(float(v) for v in np.diag(Q)), rho=float(rho),
                      rho_min_mid=float(rho_min_at(model, Q, x_mid, u_mid, rtol=1e-4)),
                      rho_envelope=float(envelope), margin=float(margin), wn=float(wn), zeta=float(zeta),
                      urdf_sha256=urdf_digest(), lqr_Q=tuple(float(v) for v in lqr_q),
                      source="scara-drake tune (the eight setpoint references)")


def load_stored() -> HinfTuning | None:
    if not TUNING_FILE.is_file():
        return None
    return HinfTuning(**json.loads(TUNING_FILE.read_text()))


_FITTED: dict = {}


def hinf_tuning(model, urdf=None, wn: float = WN) -> HinfTuning:
    """The H-inf weights for ``model`` (whose URDF is ``urdf``, None = the packaged one) at
    bandwidth ``wn`` (zeta = 1): the stored fit when the URDF is the one it was made for (at
    WN, or one of its ``fits``), else a fit at mid-range (cached per process) with rho scaled
    from the stored ratio envelope / mid-range (rho_min grows with Q: at 20 rad/s it is 56)."""
    digest = urdf_digest(urdf)
    stored = load_stored()
    if not (np.isfinite(wn) and 0 < wn <= 200):
        raise ConfigError(f"bandwidth = {wn!r}: must be within (0, 200] rad/s")
    if wn != WN:
        return _tuning_at(model, urdf, float(wn), digest, stored)
    if stored is not None and stored.urdf_sha256 == digest and stored.wn == WN and stored.zeta == ZETA \
            and stored.lqr_Q:
        return stored
    if digest not in _FITTED:
        ratio = stored.rho / stored.rho_min_mid if stored else 1.8
        x, u = mid_range_point(model)
        rho = ratio * rho_min_at(model, np.diag([WN**4, 2 * WN**2] * 4), x, u)
        for _ in range(3):  # rho_min at mid-range moves with Q: two or three rounds settle it
            q_diag, _, _ = fit_hinf_weights(model, rho)
            rho = ratio * rho_min_at(model, np.diag(q_diag), x, u)
        lqr_q, _, _ = fit_hinf_weights(model, LQR_RHO)
        _FITTED[digest] = HinfTuning(Q=tuple(float(v) for v in q_diag), rho=float(rho),
                                     rho_min_mid=float(rho / ratio), rho_envelope=float("nan"), margin=RHO_MARGIN,
                                     wn=WN, zeta=ZETA, urdf_sha256=digest, lqr_Q=tuple(float(v) for v in lqr_q),
                                     source="fitted at mid-range for this URDF (rho from the packaged ratio)")
    return _FITTED[digest]


def _tuning_at(model, urdf, wn: float, digest: str, stored) -> HinfTuning:
    """The weights at a bandwidth other than WN: stored in ``fits`` or fitted (as hinf_tuning)."""
    base = hinf_tuning(model, urdf)
    key = f"{wn:g}"
    if stored is not None and stored.urdf_sha256 == digest and key in stored.fits:
        fit = stored.fits[key]
        return replace(base, Q=tuple(fit["Q"]), rho=float(fit["rho"]), wn=wn, rho_envelope=float("nan"),
                       source=f"stored fit at {key} rad/s (mid-range, rho from the packaged ratio)")
    cache_key = (digest, key)
    if cache_key not in _FITTED:
        ratio = base.rho / base.rho_min_mid
        x, u = mid_range_point(model)
        rho = ratio * rho_min_at(model, np.diag([wn**4, 2 * wn**2] * 4), x, u)
        for _ in range(4):
            q_diag, _, _ = fit_hinf_weights(model, rho, wn)
            rho = ratio * rho_min_at(model, np.diag(q_diag), x, u)
        _FITTED[cache_key] = replace(base, Q=tuple(float(v) for v in q_diag), rho=float(rho), wn=wn,
                                     rho_min_mid=float(rho / ratio), rho_envelope=float("nan"),
                                     source=f"fitted at {key} rad/s at mid-range (rho from the packaged ratio)")
    return _FITTED[cache_key]


def write_stored(tuning: HinfTuning, path=TUNING_FILE) -> Path:
    return atomic_write_text(path, json.dumps(asdict(tuning), indent=2) + "\n")
