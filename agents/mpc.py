"""Layer-to-layer model predictive control on the LPV melt pool model.

Before each layer the controller reads theta (mean top-surface temperature at the
start of the layer, K) and the layer's laser-on mask, takes the LPV model at that
theta and solves the paper's optimal control problem over the N segments of the
layer:

    min_u  sum_{i=0}^{N} Q (d^i - d_ref)^2 + sum_{i=0}^{N-1} R (u^i - u^{i-1})^2
    s.t.   x^{i+1} = A(theta) x^i + B(theta) u^i + c(theta),  x^0 = 0,  u^{-1} = u_min,
           u_min <= u^i <= u_max where the laser is on,  u^i = 0 where it is off,

with Q = q / d_ref^2 and R = r / (u_max - u_min)^2 (:class:`lpbf_env.config.ControlWeights`).
The plan is applied open loop for the whole layer; feedback acts from layer to
layer through theta.

Both solvers work in scaled variables, which makes the problem O(1) in every
entry whatever the SI magnitudes (depths ~3e-5 m, powers ~1e2 W):

    v = (u - u_min) / (u_max - u_min)      (0 at u_min, 1 at u_max, -u_min/du where off)
    z = x / D                              (D: the target depth at construction)

so the cost is  q sum_i ((D/d_ref) z_d^i - 1)^2 + r sum_i (v^i - v^{i-1})^2,  v^{-1} = 0.

Two solvers, same problem:

* ``solver="cvxpy"``: the sparse state-space form written once with CVXPY
  parameters (DPP, so each layer only re-fills the parameters) and solved by OSQP
  with warm starts.
* ``solver="fast"``: the problem condensed to the N power variables (the depth is
  affine in the powers at fixed theta, d = Phi v + g), a dense strictly convex
  box-constrained QP, solved by a Numba projected-Newton method (Bertsekas 1982)
  warm started from the previous layer's plan.

If a solve fails (solver status not optimal, an inaccurate solution that fails
its check, an exception, a non-finite theta), the controller does not stop the
print: it applies a stated safe profile, ``fallback_power`` (default u_min) where
the laser is on and 0 elsewhere. u_min is the lowest power of the process window:
it still forms a melt pool, so the layer is still fused, and it deposits the
least energy the window allows, so it cannot be the cause of overheating; it
also is the OCP's own u^{-1}. The reason is recorded in ``last["fallback"]``.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from agents.base import BaseAgent
from agents.lpv import LPVModel, simulate_affine
from lpbf_env.config import ControlWeights, ProcessConfig

DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "data" / "lpv_thermal_dx7.npz"
"""The shipped LPV model of the thermal plant at dx = 7 um."""

SOLVERS = ("cvxpy", "fast")

_CHECK_TOL = 1e-4
"""Largest bound or dynamics violation (scaled units) accepted from a solver.

In power units that is 1e-4 (u_max - u_min) = 5 mW for the default window."""

_OSQP_DEFAULTS: dict[str, Any] = {
    # Tight tolerances plus polishing: the polished OSQP solution is the exact
    # minimiser on the detected active set, which is what lets the two solvers
    # agree to ~1e-6 instead of the ADMM tolerance.
    "eps_abs": 1e-7,
    "eps_rel": 1e-7,
    "max_iter": 20000,
    "polishing": True,
}

_FAST_DEFAULTS: dict[str, Any] = {"max_iter": 100, "tol": 1e-10}

FAST_STATUS = {0: "optimal", 1: "max_iter_reached", 2: "hessian_not_positive_definite",
               3: "non_finite"}


def load_default_model(path: str | Path | None = None) -> LPVModel:
    """Load the shipped LPV model (or ``path``), with a clear message if it is missing."""
    p = Path(path) if path is not None else DEFAULT_MODEL_PATH
    if not p.exists():
        raise FileNotFoundError(
            f"LPV model file {p} not found; produce it with `python scripts/identify.py` "
            "or pass model=LPVModel(...)"
        )
    return LPVModel.load(p)


# --------------------------------------------------------------------------- fast path kernels


@njit(cache=True)
def _condense(A, bv, cv, dinv, q, r, n):  # pragma: no cover - compiled
    """Dense QP 0.5 v'Hv + f'v + const of the scaled OCP at fixed (A, b, c).

    Depth in units of d_ref at the end of segment k: dd_k = g_k + sum_{j<=k} h_{k-j} v_j,
    with h_m = e1' A^m b and g the free response to the constant term.
    """
    h = np.empty(n)
    g = np.empty(n)
    w0 = bv[0]
    w1 = bv[1]
    x0 = 0.0
    x1 = 0.0
    for m in range(n):
        h[m] = dinv * w0
        nw0 = A[0, 0] * w0 + A[0, 1] * w1
        nw1 = A[1, 0] * w0 + A[1, 1] * w1
        w0 = nw0
        w1 = nw1
        nx0 = A[0, 0] * x0 + A[0, 1] * x1 + cv[0]
        nx1 = A[1, 0] * x0 + A[1, 1] * x1 + cv[1]
        x0 = nx0
        x1 = nx1
        g[m] = dinv * x0
    # Phi is lower-triangular Toeplitz, so S = Phi'Phi follows the O(n^2) recursion
    # S[i, j] = S[i+1, j+1] + h[n-1-i] h[n-1-j] instead of an O(n^3) product.
    H = np.empty((n, n))
    for j in range(n - 1, -1, -1):
        for i in range(j, -1, -1):
            s = h[n - 1 - i] * h[n - 1 - j]
            if j + 1 < n:
                s += H[i + 1, j + 1]
            H[i, j] = s
    for j in range(n):
        for i in range(j + 1, n):
            H[i, j] = H[j, i]
    const = q  # the d^0 = 0 term, ((0 - d_ref) / d_ref)^2
    f = np.empty(n)
    e = np.empty(n)
    for k in range(n):
        e[k] = g[k] - 1.0
        const += q * e[k] * e[k]
    for j in range(n):
        s = 0.0
        for k in range(j, n):
            s += h[k - j] * e[k]
        f[j] = 2.0 * q * s
    for i in range(n):
        for j in range(n):
            H[i, j] *= 2.0 * q
    # Rate penalty r sum (v_i - v_{i-1})^2 with v_{-1} = 0: tridiagonal 2 r D'D.
    for i in range(n):
        H[i, i] += 2.0 * r * (2.0 if i < n - 1 else 1.0)
        if i + 1 < n:
            H[i, i + 1] -= 2.0 * r
            H[i + 1, i] -= 2.0 * r
    return H, f, const


@njit(cache=True)
def _box_qp(H, f, lo, hi, x, max_iter, tol):  # pragma: no cover - compiled
    """min 0.5 x'Hx + f'x  s.t. lo <= x <= hi, H symmetric positive definite.

    Projected Newton (Bertsekas 1982, SIAM J. Control Optim. 20:221): Newton step
    on the variables that are not epsilon-active, scaled gradient on the others,
    projection on the box and an Armijo search along the projection arc. Once the
    active set is right the unit step lands on the exact face minimiser, so the
    answer is exact to rounding, not to a tolerance. Entries with lo == hi are fixed.

    Returns (x, status, iterations): status 0 converged (projected gradient
    <= tol), 1 iteration limit, 2 H not positive definite on the free set,
    3 non-finite values.
    """
    n = f.size
    g = np.empty(n)
    d = np.empty(n)
    xt = np.empty(n)
    s = np.empty(n)
    free = np.empty(n, dtype=np.int64)
    L = np.empty((n, n))
    y = np.empty(n)
    for i in range(n):
        x[i] = min(max(x[i], lo[i]), hi[i])
    it = 0
    status = 1
    while True:
        pg = 0.0
        for i in range(n):
            acc = f[i]
            for j in range(n):
                acc += H[i, j] * x[j]
            g[i] = acc
            step = min(max(x[i] - acc, lo[i]), hi[i]) - x[i]
            if abs(step) > pg:
                pg = abs(step)
        if not math.isfinite(pg):
            status = 3
            break
        if pg <= tol:
            status = 0
            break
        if it >= max_iter:
            status = 1
            break
        it += 1
        eps = min(pg, 1e-3)
        nf = 0
        for i in range(n):
            if hi[i] <= lo[i]:
                d[i] = 0.0
            elif (x[i] <= lo[i] + eps and g[i] > 0.0) or (x[i] >= hi[i] - eps and g[i] < 0.0):
                d[i] = -g[i] / H[i, i]
            else:
                free[nf] = i
                nf += 1
        # Cholesky H_FF = L L' and the Newton step d_F = -H_FF^{-1} g_F.
        for a in range(nf):
            for b in range(a + 1):
                acc = H[free[a], free[b]]
                for k in range(b):
                    acc -= L[a, k] * L[b, k]
                if a == b:
                    if not acc > 0.0:
                        return x, 2, it
                    L[a, a] = math.sqrt(acc)
                else:
                    L[a, b] = acc / L[b, b]
        for a in range(nf):
            acc = -g[free[a]]
            for k in range(a):
                acc -= L[a, k] * y[k]
            y[a] = acc / L[a, a]
        for a in range(nf - 1, -1, -1):
            acc = y[a]
            for k in range(a + 1, nf):
                acc -= L[k, a] * y[k]
            y[a] = acc / L[a, a]
        for a in range(nf):
            d[free[a]] = y[a]
        # Armijo search along the projection arc x(alpha) = P(x + alpha d); if it
        # fails (possible far from the solution), fall back to the projected gradient.
        accepted = False
        for attempt in range(2):
            if attempt == 1:
                for i in range(n):
                    d[i] = 0.0 if hi[i] <= lo[i] else -g[i] / H[i, i]
            alpha = 1.0
            for _ in range(50):
                gs = 0.0
                for i in range(n):
                    xt[i] = min(max(x[i] + alpha * d[i], lo[i]), hi[i])
                    s[i] = xt[i] - x[i]
                    gs += g[i] * s[i]
                if gs < 0.0:
                    shs = 0.0
                    for i in range(n):
                        if s[i] != 0.0:
                            acc = 0.0
                            for j in range(n):
                                acc += H[i, j] * s[j]
                            shs += s[i] * acc
                    if gs + 0.5 * shs <= 1e-4 * gs:
                        accepted = True
                        break
                alpha *= 0.5
            if accepted:
                break
        if not accepted:
            status = 1
            break
        for i in range(n):
            x[i] = xt[i]
    return x, status, it


def solve_condensed(
    A: np.ndarray,
    bv: np.ndarray,
    cv: np.ndarray,
    dinv: float,
    q: float,
    r: float,
    lo: np.ndarray,
    hi: np.ndarray,
    x0: np.ndarray,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> tuple[np.ndarray, int, int, float]:
    """Solve the scaled, condensed OCP (see the module docstring for the scaling).

    :param A: (2, 2) state matrix. :param bv: (2,) input vector per unit of v, in D.
    :param cv: (2,) constant term in D (includes B u_min). :param dinv: D / d_ref.
    :param lo: lower bounds of v (N,). :param hi: upper bounds of v (N,).
    :param x0: warm start (N,), copied.
    :return: (v, status code, iterations, objective value).
    """
    n = lo.shape[0]
    H, f, const = _condense(A, bv, cv, dinv, q, r, n)
    v, status, it = _box_qp(H, f, lo, hi, np.array(x0, dtype=np.float64), max_iter, tol)
    obj = float(0.5 * v @ H @ v + f @ v + const)
    return v, int(status), int(it), obj


# --------------------------------------------------------------------------- controller


class LPVMPCAgent(BaseAgent):
    """Layer-to-layer MPC of the melt pool depth on an :class:`LPVModel`.

    :param model: the LPV model, or a path to a ``.npz`` written by
        :meth:`LPVModel.save`; ``None`` loads :data:`DEFAULT_MODEL_PATH`.
    :param target_depth: d_ref, m (default ``ProcessConfig.target_depth``, 30 um).
    :param weights: q and r of the cost (default ``ControlWeights()``).
    :param power_min: u_min, W (default ``ProcessConfig.power_min``).
    :param power_max: u_max, W (default ``ProcessConfig.power_max``).
    :param solver: ``"cvxpy"`` (CVXPY + OSQP) or ``"fast"`` (condensed, Numba).
    :param fallback_power: power where the laser is on in the safe profile applied
        when a solve fails, W (default u_min; see the module docstring).
    :param horizon: N, segments per layer (default ``ProcessConfig.n_controls``).
    :param solver_options: overrides of the solver settings: OSQP settings for
        ``"cvxpy"`` (e.g. ``{"eps_abs": 1e-6}``), ``max_iter``/``tol`` for ``"fast"``.
        Also the way to provoke a failure in tests (``{"max_iter": 1}``).

    After each :meth:`act`, ``last`` holds the record of that call (``status``,
    ``solve_time_s``, ``clamped``, ``theta``, ``fallback`` (None or the reason),
    ``predicted_depth`` (N,) m, ``power`` (N,) W, ``cost``, ``iterations``,
    ``solver``) and ``history`` the list of all records.
    """

    def __init__(
        self,
        model: LPVModel | str | Path | None = None,
        target_depth: float | None = None,
        weights: ControlWeights | None = None,
        power_min: float | None = None,
        power_max: float | None = None,
        solver: str = "cvxpy",
        fallback_power: float | None = None,
        *,
        horizon: int | None = None,
        solver_options: Mapping[str, Any] | None = None,
    ) -> None:
        proc = ProcessConfig()
        if model is None or isinstance(model, str | Path):
            model = load_default_model(model)
        if not isinstance(model, LPVModel):
            raise TypeError(f"model must be an LPVModel or a path, got {type(model).__name__}")
        if solver not in SOLVERS:
            raise ValueError(f"solver={solver!r}; choose one of {SOLVERS}")
        self.model = model
        self.weights = weights if weights is not None else ControlWeights()
        self.power_min = float(proc.power_min if power_min is None else power_min)
        self.power_max = float(proc.power_max if power_max is None else power_max)
        if not 0.0 < self.power_min < self.power_max:
            raise ValueError(
                f"need 0 < power_min < power_max, got {self.power_min}, {self.power_max}"
            )
        if self.weights.q <= 0.0 or self.weights.r < 0.0:
            raise ValueError(f"need q > 0 and r >= 0, got {self.weights}")
        self.fallback_power = float(self.power_min if fallback_power is None else fallback_power)
        if not self.power_min <= self.fallback_power <= self.power_max:
            raise ValueError(
                f"fallback_power={self.fallback_power} W is outside "
                f"[{self.power_min}, {self.power_max}] W"
            )
        self.horizon = int(proc.n_controls if horizon is None else horizon)
        self.solver = solver
        self.solver_options = dict(solver_options or {})
        d_ref = float(proc.target_depth if target_depth is None else target_depth)
        if not d_ref > 0.0:
            raise ValueError(f"target_depth={d_ref} m must be positive")
        # The depth scale D is frozen here; d_ref itself may change later (setter),
        # which only changes the parameter D / d_ref.
        self._depth_scale = d_ref
        self._target_depth = d_ref
        self.last: dict[str, Any] = {}
        self.history: list[dict[str, Any]] = []
        self._v_prev: np.ndarray | None = None
        if solver == "cvxpy":
            self._build_cvxpy()
        else:
            self._warm_up_fast()

    # ----------------------------------------------------------------- properties

    @property
    def target_depth(self) -> float:
        """d_ref, m."""
        return self._target_depth

    @target_depth.setter
    def target_depth(self, value: float) -> None:
        value = float(value)
        if not value > 0.0:
            raise ValueError(f"target_depth={value} m must be positive")
        self._target_depth = value

    @property
    def Q(self) -> float:  # noqa: N802 - the paper's symbol
        """Depth weight q / d_ref^2, 1/m^2."""
        return self.weights.q / self._target_depth**2

    @property
    def R(self) -> float:  # noqa: N802 - the paper's symbol
        """Power-rate weight r / (u_max - u_min)^2, 1/W^2."""
        return self.weights.r / (self.power_max - self.power_min) ** 2

    @property
    def power_span(self) -> float:
        """u_max - u_min, W."""
        return self.power_max - self.power_min

    # ----------------------------------------------------------------- public API

    def reset(self) -> None:
        """Drop the warm start of the previous print (``history`` is kept)."""
        self._v_prev = None

    def act(self, observation: np.ndarray, info: Mapping[str, Any] | None) -> np.ndarray:
        """Plan the next layer.

        :param observation: ``[theta]``, K.
        :param info: env info; ``info["next_mask"]`` (bool (N,)) is the laser-on set
            of the layer (all on if absent).
        :return: power per segment, W, float64 (N,), exactly 0 where the laser is off.
        """
        theta = float(np.asarray(observation, dtype=float).reshape(-1)[0])
        mask = self._mask(info)
        rec: dict[str, Any] = {
            "theta": theta,
            "solver": self.solver,
            "status": "not_solved",
            "clamped": False,
            "fallback": None,
            "solve_time_s": float("nan"),
            "iterations": None,
            "cost": None,
            "predicted_depth": None,
            "power": None,
            "n_on": int(mask.sum()),
        }
        A = B = c = None
        u: np.ndarray | None = None
        try:
            if not math.isfinite(theta):
                raise ValueError(f"theta={theta} K is not finite")
            A, B, c, clamped = self.model.at(theta)
            rec["clamped"] = bool(clamped)
            t0 = time.perf_counter()
            v, status, iterations = self._solve(A, B, c, mask)
            rec["solve_time_s"] = time.perf_counter() - t0
            rec["status"] = status
            rec["iterations"] = iterations
            if v is None:
                rec["fallback"] = f"solver status {status!r}"
            else:
                u = self._to_power(v, mask)
        except Exception as exc:  # a failed solve must not stop the print
            rec["status"] = rec["status"] if rec["status"] != "not_solved" else "error"
            rec["fallback"] = f"{type(exc).__name__}: {exc}"
            u = None
        if u is None:
            u = self.fallback_profile(mask)
        rec["power"] = u.copy()
        if A is not None:
            x = simulate_affine(A, B, c, u)
            rec["predicted_depth"] = x[:, 0].copy()
            rec["cost"] = self._cost_from_depth(x[:, 0], u)
        self.last = rec
        self.history.append(rec)
        return u

    def fallback_profile(self, mask: np.ndarray) -> np.ndarray:
        """The safe profile: ``fallback_power`` where the laser is on, 0 elsewhere, W."""
        mask = np.asarray(mask, dtype=bool)
        return np.where(mask, self.fallback_power, 0.0).astype(np.float64)

    def cost(self, theta: float, power: np.ndarray) -> float:
        """The OCP cost of ``power`` (W, (N,)) at ``theta`` (K) on the model, in SI.

        sum_{i=0}^{N} Q (d^i - d_ref)^2 + sum_{i=0}^{N-1} R (u^i - u^{i-1})^2, with
        d^0 = 0 and u^{-1} = u_min; dimensionless.
        """
        x = self.model.simulate(theta, power)
        return self._cost_from_depth(x[:, 0], np.asarray(power, dtype=float))

    # ----------------------------------------------------------------- internals

    def _cost_from_depth(self, depth: np.ndarray, power: np.ndarray) -> float:
        d = np.concatenate([[0.0], depth])
        du = np.diff(np.concatenate([[self.power_min], power]))
        return float(self.Q * np.sum((d - self._target_depth) ** 2) + self.R * np.sum(du**2))

    def _mask(self, info: Mapping[str, Any] | None) -> np.ndarray:
        raw = None if info is None else info.get("next_mask")
        if raw is None:
            return np.ones(self.horizon, dtype=bool)
        mask = np.asarray(raw, dtype=bool).reshape(-1)
        if mask.shape[0] != self.horizon:
            raise ValueError(f"next_mask has {mask.shape[0]} entries, horizon is {self.horizon}")
        return mask

    def _scaled(self, A: np.ndarray, B: np.ndarray, c: np.ndarray, mask: np.ndarray):
        """Model and bounds in the scaled variables (v, z = x / D)."""
        D = self._depth_scale
        du = self.power_span
        bv = np.ascontiguousarray(B * (du / D), dtype=np.float64)
        cv = np.ascontiguousarray((B * self.power_min + c) / D, dtype=np.float64)
        off = -self.power_min / du  # v of u = 0
        lo = np.where(mask, 0.0, off)
        hi = np.where(mask, 1.0, off)
        return np.ascontiguousarray(A, dtype=np.float64), bv, cv, lo, hi, D / self._target_depth

    def _to_power(self, v: np.ndarray, mask: np.ndarray) -> np.ndarray:
        u = self.power_min + self.power_span * np.asarray(v, dtype=float)
        u = np.clip(u, self.power_min, self.power_max)
        u[~mask] = 0.0
        return u

    def _solve(self, A: np.ndarray, B: np.ndarray, c: np.ndarray, mask: np.ndarray):
        """(v or None, status, iterations); the seam tests patch to provoke failures."""
        if self.solver == "cvxpy":
            return self._solve_cvxpy(A, B, c, mask)
        return self._solve_fast(A, B, c, mask)

    # ----------------------------------------------------------------- fast path

    def _warm_up_fast(self) -> None:
        # Compile (or load from the Numba cache) now rather than inside the first layer.
        n = self.horizon
        A = np.array([[0.5, 0.0], [0.0, 0.5]])
        solve_condensed(A, np.array([0.1, 0.1]), np.array([0.1, 0.1]), 1.0, 1.0, 0.1,
                        np.zeros(n), np.ones(n), np.zeros(n))

    def _solve_fast(self, A, B, c, mask):
        As, bv, cv, lo, hi, dinv = self._scaled(A, B, c, mask)
        opts = {**_FAST_DEFAULTS, **self.solver_options}
        x0 = self._v_prev if self._v_prev is not None else np.zeros(self.horizon)
        v, code, iterations, _ = solve_condensed(
            As, bv, cv, dinv, self.weights.q, self.weights.r, lo, hi, x0,
            int(opts["max_iter"]), float(opts["tol"]),
        )
        status = FAST_STATUS.get(code, f"code_{code}")
        if code != 0 or not np.all(np.isfinite(v)):
            return None, status, iterations
        self._v_prev = v.copy()
        return v, status, iterations

    # ----------------------------------------------------------------- CVXPY path

    def _build_cvxpy(self) -> None:
        import cvxpy as cp

        n = self.horizon
        q, r = self.weights.q, self.weights.r
        v = cp.Variable(n, name="v")  # (u - u_min) / (u_max - u_min)
        z = cp.Variable((2, n + 1), name="z")  # x / D, columns x^0..x^N
        par = {
            "A": cp.Parameter((2, 2), name="A"),
            "B": cp.Parameter((2, 1), name="B"),  # B (u_max - u_min) / D
            "c": cp.Parameter((2, 1), name="c"),  # (B u_min + c) / D
            "mask": cp.Parameter(n, name="mask"),  # 1.0 where the laser is on, else 0.0
            "d_ref_inv": cp.Parameter(nonneg=True, name="d_ref_inv"),  # D / d_ref
        }
        # Bounds affine in the mask, u in [mask u_min, mask u_max], in units of v:
        # [0, 1] where on, [off, off] (u = 0) where off. One parameter instead of two
        # bound vectors keeps the per-layer parameter update cheaper.
        off = -self.power_min / self.power_span
        lower = off * (1.0 - par["mask"])
        upper = off + (1.0 - off) * par["mask"]
        ones = np.ones((1, n))
        diff = np.eye(n) - np.eye(n, k=-1)  # rows v_i - v_{i-1}, v_{-1} = 0
        constraints = [
            z[:, 0] == 0,
            z[:, 1:] == par["A"] @ z[:, :-1] + par["B"] @ cp.reshape(v, (1, n), order="C")
            + par["c"] @ ones,
            v >= lower,
            v <= upper,
        ]
        # sum_{i=1}^{N} q ((d^i - d_ref)/d_ref)^2 plus the constant i = 0 term q.
        objective = (
            q * cp.sum_squares(par["d_ref_inv"] * z[0, 1:] - 1.0)
            + q
            + r * cp.sum_squares(diff @ v)
        )
        problem = cp.Problem(cp.Minimize(objective), constraints)
        # DPP: re-solving only re-fills parameters, no re-canonicalisation per layer.
        # (An explicit check rather than ``assert``, which ``python -O`` would strip.)
        if not problem.is_dpp():
            raise RuntimeError("the MPC problem must be DPP-compliant")
        self._cp = cp
        self._problem = problem
        self._var_v = v
        self._var_z = z
        self._par = par
        # Canonicalise now (~0.1 s) so that the first layer pays only a solve.
        problem.get_problem_data(cp.OSQP)

    @property
    def problem(self) -> Any:
        """The CVXPY problem (``solver="cvxpy"`` only)."""
        if self.solver != "cvxpy":
            raise AttributeError("the fast solver has no CVXPY problem")
        return self._problem

    def _solve_cvxpy(self, A, B, c, mask):
        cp = self._cp
        As, bv, cv, lo, hi, dinv = self._scaled(A, B, c, mask)
        p = self._par
        p["A"].value = As
        p["B"].value = bv.reshape(2, 1)
        p["c"].value = cv.reshape(2, 1)
        p["mask"].value = mask.astype(np.float64)
        p["d_ref_inv"].value = dinv
        opts = {**_OSQP_DEFAULTS, **self.solver_options}
        with warnings.catch_warnings():
            # CVXPY warns on inaccurate solutions; the status is checked right below
            # and a failure is recorded in ``last["fallback"]`` instead.
            warnings.simplefilter("ignore", UserWarning)
            self._problem.solve(solver=cp.OSQP, warm_start=True, **opts)
        status = str(self._problem.status)
        stats = self._problem.solver_stats
        iterations = None if stats is None else stats.num_iters
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            return None, status, iterations
        v = self._var_v.value
        z = self._var_z.value
        if v is None or z is None or not (np.all(np.isfinite(v)) and np.all(np.isfinite(z))):
            return None, f"{status} (no finite solution)", iterations
        # Accept the solution only if it is what it claims to be: within the bounds
        # and on the model's trajectory, to a tolerance that matters physically.
        bound_viol = float(max(np.max(lo - v), np.max(v - hi), 0.0))
        dyn = z[:, 1:] - (As @ z[:, :-1] + bv[:, None] * v[None, :] + cv[:, None])
        dyn_viol = float(max(np.max(np.abs(dyn)), np.max(np.abs(z[:, 0]))))
        if bound_viol > _CHECK_TOL or dyn_viol > _CHECK_TOL:
            return (
                None,
                f"{status} (check failed: bound violation {bound_viol:.2e}, "
                f"dynamics residual {dyn_viol:.2e})",
                iterations,
            )
        return np.asarray(v, dtype=float), status, iterations
