"""Cross-checks of the analytic model (scara_drake.robot.model) against Drake's MultibodyPlant.

Drake's plant, built from the URDF, is the ground truth. Each check evaluates both sides
at the same random states and reports the largest absolute and relative error.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff
from pydrake.systems.framework import OutputPortSelection
from pydrake.systems.primitives import FirstOrderTaylorApproximation

from scara_drake.base.state import drake_from_paper, join, paper_from_drake, paper_matrix_from_drake, split
from scara_drake.robot.model import ScaraModel
from scara_drake.robot.parameters import ScaraParameters
from scara_drake.robot.plant import apply_parameters, make_plant


def random_states(params, n: int, seed: int = 0, speed_factor: float = 2.0, effort_fraction: float = 0.95):
    """``n`` random (x, u) pairs: positions over the whole joint ranges, speeds up to
    ``speed_factor`` times the URDF speed limits, inputs within ``effort_fraction`` of the
    effort limits (the plant clamps beyond them, which would zero columns of B)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(params.q_lower), np.array(params.q_upper)
    q = rng.uniform(lo, hi, size=(n, 4))
    vmax = speed_factor * np.array(params.v_limit)
    v = rng.uniform(-vmax, vmax, size=(n, 4))
    umax = effort_fraction * np.array(params.effort_limit)
    u = rng.uniform(-umax, umax, size=(n, 4))
    return join(q, v), u


@dataclass
class CheckResult:
    name: str
    max_abs: float
    max_rel: float
    tolerance: float
    kind: str  # "abs" or "rel": which error the tolerance bounds

    @property
    def passed(self) -> bool:
        err = self.max_abs if self.kind == "abs" else self.max_rel
        return bool(np.isfinite(err) and err <= self.tolerance)


def _errors(ours, theirs):
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    abs_err = np.abs(ours - theirs)
    scale = np.maximum(np.abs(theirs).max(axis=tuple(range(1, theirs.ndim)), keepdims=True), 1e-300)
    return float(abs_err.max()), float((abs_err / scale).max())


class DrakeReference:
    """Drake's dynamics and linearizations of the SCARA plant, in the paper's state order."""

    def __init__(self, urdf=None, params=None):
        self.plant = make_plant(urdf)
        self.context = self.plant.CreateDefaultContext()
        self.port = self.plant.get_actuation_input_port()
        self.plant_ad = self.plant.ToAutoDiffXd()
        self.context_ad = self.plant_ad.CreateDefaultContext()
        if params is not None:
            apply_parameters(self.plant, self.context, params)
            self.context_ad.SetTimeStateAndParametersFrom(self.context)

    def _set(self, x, u):
        self.plant.SetPositionsAndVelocities(self.context, drake_from_paper(x))
        self.port.FixValue(self.context, np.asarray(u, float))

    def mass_matrix(self, x):
        self._set(x, np.zeros(4))
        return self.plant.CalcMassMatrix(self.context)

    def coriolis(self, x):
        self._set(x, np.zeros(4))
        return self.plant.CalcBiasTerm(self.context)

    def gravity(self, x):
        self._set(x, np.zeros(4))
        return -self.plant.CalcGravityGeneralizedForces(self.context)  # Drake's is the force on the joints

    def friction(self, x):
        """d~ recovered from the plant's equations of motion: tau - M v' - C v - G."""
        u = np.zeros(4)
        self._set(x, u)
        vdot = self.plant.EvalTimeDerivatives(self.context).CopyToVector()[4:]
        return (u - self.plant.CalcMassMatrix(self.context) @ vdot
                - self.plant.CalcBiasTerm(self.context)
                + self.plant.CalcGravityGeneralizedForces(self.context))

    def xdot(self, x, u):
        self._set(x, u)
        return paper_from_drake(self.plant.EvalTimeDerivatives(self.context).CopyToVector())

    def taylor(self, x, u):
        """(A, B) from ``FirstOrderTaylorApproximation`` of the plant."""
        self._set(x, u)
        lin = FirstOrderTaylorApproximation(
            self.plant, self.context, input_port_index=self.port.get_index(),
            output_port_index=OutputPortSelection.kNoOutput)
        return paper_matrix_from_drake(lin.A()), paper_matrix_from_drake(lin.B(), columns=False)

    def autodiff(self, x, u):
        """(A, B) by forward-mode autodiff through ``plant.ToAutoDiffXd()``."""
        xu = InitializeAutoDiff(np.concatenate([drake_from_paper(x), u]))
        self.plant_ad.SetPositionsAndVelocities(self.context_ad, xu[:8, 0])
        self.plant_ad.get_actuation_input_port().FixValue(self.context_ad, xu[8:, 0])
        xdot = self.plant_ad.EvalTimeDerivatives(self.context_ad).CopyToVector()
        jac = ExtractGradient(xdot)
        return paper_matrix_from_drake(jac[:, :8]), paper_matrix_from_drake(jac[:, 8:], columns=False)


def finite_difference_jacobians(model: ScaraModel, x, u, h: float = 1e-6):
    """Central differences of the model's x' = f(x) + g(x) u, step ``h`` scaled per entry."""
    x, u = np.asarray(x, float), np.asarray(u, float)
    a = np.empty((8, 8))
    b = np.empty((8, 4))
    for j in range(8):
        step = h * max(1.0, abs(x[j]))
        dx = np.zeros(8)
        dx[j] = step
        a[:, j] = (model.xdot(x + dx, u) - model.xdot(x - dx, u)) / (2 * step)
    for j in range(4):
        step = h * max(1.0, abs(u[j]))
        du = np.zeros(4)
        du[j] = step
        b[:, j] = (model.xdot(x, u + du) - model.xdot(x, u - du)) / (2 * step)
    return a, b


# Tolerances. Model quantities are a few floating-point operations from Drake's
# (measured max relative error ~1e-15); the linearizations are bounded at 1e-8 relative
# as issue #2 requires (measured ~1e-14); central differences at h = 1e-6 are accurate to
# O(h^2) plus rounding O(eps/h) ~ 1e-9 relative (measured ~1e-9), bounded at 1e-6.
TOLERANCES = {
    "mass_matrix": (1e-12, "rel"),
    "coriolis": (1e-12, "rel"),
    "gravity": (1e-12, "rel"),
    "friction": (1e-12, "rel"),
    "xdot": (1e-12, "rel"),
    "A_taylor": (1e-8, "rel"),
    "B_taylor": (1e-8, "rel"),
    "A_autodiff": (1e-8, "rel"),
    "B_autodiff": (1e-8, "rel"),
    "A_finite_diff": (1e-6, "rel"),
    "B_finite_diff": (1e-6, "rel"),
}


def model_terms(model: ScaraModel, xs) -> dict:
    """The analytic model's terms of eq. (1)-(3) at the states ``xs`` (N, 8), by the names of
    :class:`DrakeReference`'s methods that compute them from the plant."""
    q, v = split(xs)
    return {
        "mass_matrix": model.mass_matrix(q),
        "coriolis": model.coriolis(q, v),
        "gravity": model.gravity(q),
        "friction": model.friction(v),
    }


def run_checks(n: int = 200, seed: int = 0, urdf=None, params=None) -> list[CheckResult]:
    """All cross-checks at ``n`` random states; returns one :class:`CheckResult` per quantity."""
    nominal = ScaraParameters.from_urdf(urdf)
    params = params or nominal
    model = ScaraModel(params)
    ref = DrakeReference(urdf, params if params is not nominal else None)
    xs, us = random_states(params, n, seed)
    ours = {**model_terms(model, xs), "xdot": model.xdot(xs, us)}
    a, b = model.jacobians(xs, us)
    theirs = {k: [] for k in TOLERANCES}
    fd = [finite_difference_jacobians(model, x, u) for x, u in zip(xs, us)]
    for x, u in zip(xs, us):
        theirs["mass_matrix"].append(ref.mass_matrix(x))
        theirs["coriolis"].append(ref.coriolis(x))
        theirs["gravity"].append(ref.gravity(x))
        theirs["friction"].append(ref.friction(x))
        theirs["xdot"].append(ref.xdot(x, u))
        at, bt = ref.taylor(x, u)
        aa, ba = ref.autodiff(x, u)
        theirs["A_taylor"].append(at)
        theirs["B_taylor"].append(bt)
        theirs["A_autodiff"].append(aa)
        theirs["B_autodiff"].append(ba)
    ours.update({"A_taylor": a, "B_taylor": b, "A_autodiff": a, "B_autodiff": b,
                 "A_finite_diff": a, "B_finite_diff": b})
    theirs["A_finite_diff"] = [f[0] for f in fd]
    theirs["B_finite_diff"] = [f[1] for f in fd]
    results = []
    for name, (tol, kind) in TOLERANCES.items():
        max_abs, max_rel = _errors(ours[name], np.array(theirs[name]))
        results.append(CheckResult(name, max_abs, max_rel, tol, kind))
    return results


def time_jacobians(repeats: int = 2000, seed: int = 1):
    """Median wall time [s] of one analytic ``jacobians`` call and one Drake autodiff one."""
    model = ScaraModel()
    ref = DrakeReference()
    xs, us = random_states(model.params, 50, seed)

    def median_time(fn, reps):
        times = []
        for i in range(reps):
            x, u = xs[i % len(xs)], us[i % len(us)]
            t0 = time.perf_counter()
            fn(x, u)
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    return {
        "analytic": median_time(model.jacobians, repeats),
        "drake_autodiff": median_time(ref.autodiff, max(repeats // 10, 50)),
        "drake_taylor": median_time(ref.taylor, max(repeats // 10, 50)),
    }
