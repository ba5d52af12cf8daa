"""The LPV-MPC agent: plans each layer on the LPV model at the layer's theta, with the
offset-free bias estimate of :mod:`agents.estimation` and a fallback chain for failed
solves.

Before each layer the controller reads theta (mean top-surface temperature at the
start of the layer, K) and the layer's laser-on mask, takes the LPV model at that
theta plus the bias estimate and solves the OCP of :mod:`agents.mpc` over the N
segments of the layer: condensed and solved in one compiled call
(:func:`agents.mpc.qp.plan_layer`, ``solver="fast"``, the default), condensed and
handed to DAQP (``solver="daqp"``, a maintained dual active-set solver), or in
sparse form through CVXPY + OSQP (``solver="cvxpy"``). The plan is applied open loop
for the whole layer; feedback acts from layer to layer through theta and through the
bias estimate.

What is shared with the nominal agent (the model of the env's plant, the settings,
the masks, the estimate): :class:`agents.model_agent.ModelAgent`.

If a solve fails (solver status not optimal, an inaccurate solution that fails
its check, an exception), the controller does not stop the print; it tries, in
order, and records each attempt in ``last["attempts"]`` and the one used in
``last["fallback"]``:

1. the other solver on the same problem (``cvxpy`` for ``fast`` and ``daqp``,
   ``fast`` for ``cvxpy``);
2. the last good plan (previous layer's powers on the segments lit in both,
   the nominal power on newly lit ones);
3. the nominal power: the constant power whose model steady-state depth is
   d_ref (clipped to the bounds), raised to u_max if the model predicts that it
   does not melt through the layer thickness.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from agents.estimation import BiasNoise
from agents.lpv import LPVModel, run_starts, simulate_affine
from agents.model_agent import ModelAgent, load_model
from agents.mpc.cvxpy_form import build_problem, solve_problem
from agents.mpc.qp import FAST_DEFAULTS, FAST_STATUS, condensed, plan_layer
from lpbf_env.config import ControlWeights
from lpbf_env.env import cost_terms

SOLVERS = ("fast", "daqp", "cvxpy")

load_default_model = load_model
"""Load the shipped LPV model (or a path); :func:`agents.model_agent.load_model`."""


# --------------------------------------------------------------------------- controller


class LPVMPCAgent(ModelAgent):
    """Layer-to-layer MPC of the melt pool depth on an :class:`LPVModel`.

    Build it for the environment it will control with :meth:`from_env` (N, bounds,
    target depth, weights, laser-off cost, layer thickness, masks and the model of
    the env's plant); the constructor's defaults are the paper's setup.

    :param model: the LPV model, or a path to a ``.npz`` written by
        :meth:`LPVModel.save`; ``None`` loads :data:`DEFAULT_MODEL_PATH`.
    :param target_depth: d_ref, m (default ``ProcessConfig.target_depth``, 30 um).
    :param weights: q, r and ``laser_off_cost`` of the cost (default ``ControlWeights()``).
    :param power_min: u_min, W (default ``ProcessConfig.power_min``).
    :param power_max: u_max, W (default ``ProcessConfig.power_max``).
    :param solver: ``"fast"`` (default), ``"daqp"`` or ``"cvxpy"`` (:data:`SOLVERS`).
    :param estimator: ``"kalman"`` (default: the bias filter with the model's noise
        figures, :mod:`agents.estimation`) or ``"off"`` (the paper's controller).
    :param noise: the filter's noise figures (default the model's ``bias_noise``).
    :param layer_thickness: m, the depth the nominal fallback must melt through
        (default ``ProcessConfig.layer_thickness``).
    :param horizon: N, segments per layer (default ``ProcessConfig.n_controls``).
    :param masks: optional (n_layers, N) bool laser-on sets, used when an ``info``
        carries no ``next_mask`` (then ``info["next_layer"]`` indexes them).
    :param solver_options: overrides of the solver settings: OSQP settings for
        ``"cvxpy"`` (e.g. ``{"eps_abs": 1e-6}``), ``max_iter``/``tol`` for ``"fast"``,
        DAQP settings for ``"daqp"``. They apply to the primary solver only (the
        fallback solver runs with its defaults). Also the way to provoke a failure in
        tests (``{"max_iter": 1}``).

    After each :meth:`act`, ``last`` holds the record of that call (``status``,
    ``solve_time_s`` (wall time of all solver attempts, s; None if no solver ran),
    ``clamped``, ``theta``, ``fallback`` (None, or which step of the chain gave the
    plan: ``"other_solver"``, ``"last_plan"``, ``"nominal"``), ``attempts`` (list of
    (what, status)), ``disturbance`` (delta used, m), ``predicted_depth`` (N,) m,
    ``power`` (N,) W, ``cost``, ``iterations``, ``solver``) and ``history`` the
    records of the print (at most :data:`agents.model_agent.MAX_HISTORY`).
    """

    def __init__(
        self,
        model: LPVModel | str | Path | None = None,
        target_depth: float | None = None,
        weights: ControlWeights | None = None,
        power_min: float | None = None,
        power_max: float | None = None,
        solver: str = "fast",
        estimator: str = "kalman",
        *,
        noise: BiasNoise | None = None,
        layer_thickness: float | None = None,
        horizon: int | None = None,
        masks: np.ndarray | None = None,
        solver_options: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(model, target_depth, power_min, power_max, estimator, noise=noise,
                         layer_thickness=layer_thickness, horizon=horizon, masks=masks)
        if solver not in SOLVERS:
            raise ValueError(f"solver={solver!r}; choose one of {SOLVERS}")
        self.weights = weights if weights is not None else ControlWeights()
        self.solver = solver
        self.solver_options = dict(solver_options or {})
        # The depth scale D is frozen here; d_ref itself may change later (setter),
        # which only changes the parameter D / d_ref.
        self._depth_scale = self._target_depth
        self._v_prev: np.ndarray | None = None
        self._last_good: np.ndarray | None = None
        self._cvx_cache: dict[bytes, dict[str, Any]] = {}
        if solver == "cvxpy":
            self._build_cvxpy(None)
        if solver == "daqp":
            import daqp  # noqa: F401  (the control extra; fail here, not in a layer)
        self._warm_up_fast()

    @classmethod
    def _env_settings(cls, env: Any) -> dict[str, Any]:
        cfg = getattr(env, "unwrapped", env).cfg
        return {**super()._env_settings(env), "weights": cfg.weights}

    def _settings_pairs(self, env: Any) -> dict[str, tuple[Any, Any]]:
        w = getattr(env, "unwrapped", env).cfg.weights
        return {**super()._settings_pairs(env),
                "q": (w.q, self.weights.q), "r": (w.r, self.weights.r),
                "laser_off_cost": (w.laser_off_cost, self.weights.laser_off_cost)}

    # ----------------------------------------------------------------- properties

    @property
    def lit_form(self) -> bool:
        """True for the lit-segment OCP, False for the paper's literal form."""
        return self.weights.laser_off_cost == "lit"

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
        """Forget the print: warm start, last good plan, bias estimate, history."""
        super().reset()
        self._v_prev = None
        self._last_good = None

    def act(self, observation: np.ndarray, info: Mapping[str, Any] | None) -> np.ndarray:
        """Plan the next layer.

        :param observation: ``[theta]``, K: shape (1,), finite and positive.
        :param info: env info; ``info["next_mask"]`` (bool (N,)) is the laser-on set
            of the layer (all on if absent); ``info["depth"]``, ``info["power"]`` and
            ``info["theta"]`` of the layer just printed update the bias estimate.
        :return: power per segment, W, float64 (N,), exactly 0 where the laser is off.
        :raises ValueError: an observation that is not ``[theta]`` (another shape, a
            non-finite or non-positive theta), a mask of another length or with
            non-boolean entries, or layer traces (``depth``, ``power``, ``theta``) of the
            wrong shape or with non-finite values. Bad input is refused rather than
            planned around: the fallback chain is for solver failures only.
        """
        theta, mask = self._begin(observation, info)
        delta = self.disturbance
        attempts: list[tuple[str, str]] = []
        rec: dict[str, Any] = {
            "theta": theta, "solver": self.solver, "status": "not_solved", "clamped": False,
            "fallback": None, "attempts": attempts, "solve_time_s": None, "iterations": None,
            "cost": None, "predicted_depth": None, "power": None, "n_on": int(mask.sum()),
            "disturbance": delta,
        }
        u = None
        elapsed = 0.0
        other = "fast" if self.solver == "cvxpy" else "cvxpy"
        for which, name in ((self.solver, None), (other, "other_solver")):
            t0 = time.perf_counter()
            try:
                u, status, iterations, depth, cost = self._solve(theta, delta, mask, which)
            except Exception as exc:  # a failed solve must not stop the print
                u, status, iterations = None, f"{type(exc).__name__}: {exc}", None
            elapsed += time.perf_counter() - t0
            attempts.append((which, status))
            if name is None:
                rec["status"], rec["iterations"] = status, iterations
            if u is not None:
                rec["fallback"] = name
                rec["predicted_depth"], rec["cost"] = depth, cost
                break
        rec["solve_time_s"] = elapsed
        if u is None:
            u, rec["fallback"] = self._fallback_plan(mask, rec)
            A, B, c, _ = self.model.at(theta)
            c = c + np.array([delta, 0.0])
            x = simulate_affine(A, B, c, u, run_starts(mask) if self.lit_form else None)
            rec["predicted_depth"] = x[:, 0]
            rec["cost"] = self._cost_from_depth(x[:, 0], u, mask)
        else:
            self._last_good = u
        rec["clamped"] = self._clamped(theta)
        rec["power"] = u
        self._finish(rec, theta, mask)
        return u.copy()

    def cost(self, theta: float, power: np.ndarray, mask: np.ndarray | None = None) -> float:
        """The OCP cost of ``power`` (W, (N,)) at ``theta`` (K) on the model, with the
        current bias estimate; dimensionless.

        Lit form: sum over lit i of Q (d^{i+1} - d_ref)^2 + R (u^i - u^{i-1})^2, each
        lit run from x = 0 and u_min. Paper form: sum_{i=0}^{N} Q (d^i - d_ref)^2 +
        sum_{i=0}^{N-1} R (u^i - u^{i-1})^2, d^0 = 0, u^{-1} = u_min.
        ``mask`` defaults to ``power > 0``.
        """
        power = np.asarray(power, dtype=float)
        mask = power > 0 if mask is None else np.asarray(mask, dtype=bool)
        A, B, c, _ = self.model.at(theta)
        c = c + np.array([self.disturbance, 0.0])
        x = simulate_affine(A, B, c, power, run_starts(mask) if self.lit_form else None)
        return self._cost_from_depth(x[:, 0], power, mask)

    # ----------------------------------------------------------------- internals

    def _cost_from_depth(self, depth: np.ndarray, power: np.ndarray, mask: np.ndarray) -> float:
        track, smooth = cost_terms(depth, power, mask, self._target_depth, self.power_min,
                                   self.power_max, self.weights)
        # the paper's form also charges d^0 = 0 (a constant q)
        return float(track + smooth + (0.0 if self.lit_form else self.weights.q))

    def _fallback_plan(self, mask, rec) -> tuple[np.ndarray, str]:
        nominal = self.nominal_power(rec["theta"])
        if self._last_good is not None:
            last = self._last_good
            u = np.where(mask, np.where(last > 0, last, nominal), 0.0)
            rec["attempts"].append(("last_plan", "used"))
            return u.astype(np.float64), "last_plan"
        rec["attempts"].append(("nominal", f"{nominal:.2f} W"))
        return np.where(mask, nominal, 0.0).astype(np.float64), "nominal"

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

    def _solve(self, theta: float, delta: float, mask: np.ndarray, which: str | None = None):
        """(u or None, status, iterations, predicted depth, cost) of the plan at ``theta``
        with the bias ``delta``; the seam tests patch to provoke failures."""
        which = self.solver if which is None else which
        primary = which == self.solver
        if which == "fast":
            return self._solve_fast(theta, delta, mask, primary)
        A, B, c, _ = self.model.at(theta)
        c = c + np.array([delta, 0.0])
        if which == "cvxpy":
            v, status, iterations = self._solve_cvxpy(A, B, c, mask, primary)
        else:
            v, status, iterations = self._solve_daqp(A, B, c, mask, primary)
        if v is None:
            return None, status, iterations, None, None
        self._v_prev = np.asarray(v, dtype=float).copy()
        u = self._to_power(v, mask)
        x = simulate_affine(A, B, c, u, run_starts(mask) if self.lit_form else None)
        return u, status, iterations, x[:, 0], self._cost_from_depth(x[:, 0], u, mask)

    # ----------------------------------------------------------------- fast path

    def _warm_up_fast(self) -> None:
        # Compile (or load from the Numba cache) now rather than inside the first layer.
        n = self.horizon
        for lit_form in (True, False):
            self._solve_fast(float(self.model.thetas[0]), 0.0, np.ones(n, dtype=bool), False,
                             lit_form=lit_form, keep=False)

    def _solve_fast(self, theta, delta, mask, primary=True, lit_form=None, keep=True):
        opts = {**FAST_DEFAULTS, **(self.solver_options if primary else {})}
        x0 = self._v_prev if self._v_prev is not None else np.zeros(self.horizon)
        u, v, depth, cost, code, iterations, clamped = plan_layer(
            *self._knots, theta, delta, mask, self.lit_form if lit_form is None else lit_form,
            self.power_min, self.power_span, self._depth_scale, self._target_depth,
            self.weights.q, self.weights.r, x0, int(opts["max_iter"]), float(opts["tol"]))
        status = FAST_STATUS.get(code, f"code_{code}")
        if code != 0 or not np.all(np.isfinite(v)):
            return None, status, iterations, None, None
        if keep:
            self._v_prev = v
        return u, status, iterations, depth, cost

    # ----------------------------------------------------------------- DAQP path

    def _solve_daqp(self, A, B, c, mask, primary=True):
        """The condensed QP (:func:`agents.mpc.qp.condensed`) solved by DAQP (Arnstrom,
        Bemporad and Axehill 2022, IEEE TAC 67:4362), box constraints as simple bounds."""
        import daqp

        As, bv, cv, lo, hi, dinv = self._scaled(A, B, c, mask)
        H, f, _ = condensed(As, bv, cv, dinv, self.weights.q, self.weights.r, self.horizon,
                            mask if self.lit_form else None)
        fixed = lo >= hi
        # DAQP wants a positive definite H: the fixed (laser-off) entries are taken
        # out, their constant contribution moved into f.
        free = ~fixed
        v = lo.copy()
        if free.any():
            Hf = np.ascontiguousarray(H[np.ix_(free, free)])
            ff = np.ascontiguousarray(f[free] + H[np.ix_(free, fixed)] @ lo[fixed])
            opts = dict(self.solver_options) if primary else {}
            x, _, flag, info = daqp.solve(Hf, ff, np.zeros((0, int(free.sum()))),
                                          np.ascontiguousarray(hi[free]),
                                          np.ascontiguousarray(lo[free]),
                                          np.zeros(int(free.sum()), dtype=np.int32), **opts)
            if flag != 1 or not np.all(np.isfinite(x)):
                return None, f"daqp_exitflag_{flag}", info.get("iterations")
            v[free] = x
            return v, "optimal", int(info.get("iterations", 0))
        return v, "optimal", 0

    # ----------------------------------------------------------------- CVXPY path

    def _build_cvxpy(self, mask: np.ndarray | None = None) -> dict[str, Any]:
        """The CVXPY problem of one laser-on set (:func:`agents.mpc.cvxpy_form.build_problem`),
        cached by mask: a part has few distinct masks."""
        mask = (np.ones(self.horizon, dtype=bool) if mask is None
                else np.asarray(mask, dtype=bool))
        key = mask.tobytes()
        if key not in self._cvx_cache:
            self._cvx_cache[key] = build_problem(mask, self.weights.q, self.weights.r,
                                                 self.power_min, self.power_span, self.lit_form)
        return self._cvx_cache[key]

    @property
    def problem(self) -> Any:
        """The CVXPY problem of the fully lit layer (DPP; one is cached per mask)."""
        return self._build_cvxpy(None)["problem"]

    def _solve_cvxpy(self, A, B, c, mask, primary=True):
        entry = self._build_cvxpy(mask)
        As, bv, cv, _, _, dinv = self._scaled(A, B, c, mask)
        return solve_problem(entry, As, bv, cv, dinv, self.solver_options if primary else {})
