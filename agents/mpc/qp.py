"""The LPV-MPC's fast path: the layer's OCP condensed to a dense box-constrained QP in the
N scaled powers and solved by a Numba projected-Newton method.

At fixed theta the depth is affine in the powers, d = Phi v + g (Phi lower-triangular
Toeplitz of the impulse response, block-diagonal over the lit runs in the lit-segment
form), so the OCP of :mod:`agents.mpc` is the strictly convex QP
min 0.5 v'Hv + f'v s.t. lo <= v <= hi, in the scaled variables v (powers) and z = x / D
(states) the package docstring defines.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from agents.lpv.fast import depth_run, model_at

FAST_DEFAULTS: dict[str, int | float] = {"max_iter": 100, "tol": 1e-10}
"""Default settings of :func:`solve_condensed`: iteration limit and projected-gradient
tolerance (scaled units)."""

FAST_STATUS = {0: "optimal", 1: "max_iter_reached", 2: "hessian_not_positive_definite",
               3: "non_finite"}
"""Status names of the codes :func:`solve_condensed` returns."""

@njit(cache=True)
def _responses(A, bv, cv, dinv, n):  # pragma: no cover - compiled
    """Depth responses of x+ = A x + b v + c from x = 0, in units of d_ref: the impulse
    response h_m = e1' A^m b / d_ref and the free response g_m to the constant term
    (depth at the end of segment m with v = 0), m = 0 .. n-1."""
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
    return h, g


@njit(cache=True)
def _gram(h):  # pragma: no cover - compiled
    """S = Phi'Phi of the lower-triangular Toeplitz Phi built from h (n x n, symmetric).

    S[a, b] = sum_{k=max(a,b)}^{n-1} h_{k-a} h_{k-b}, by the O(n^2) recursion
    S[i, j] = S[i+1, j+1] + h[n-1-i] h[n-1-j] instead of an O(n^3) product.
    """
    n = h.shape[0]
    S = np.empty((n, n))
    for j in range(n - 1, -1, -1):
        for i in range(j, -1, -1):
            s = h[n - 1 - i] * h[n - 1 - j]
            if j + 1 < n:
                s += S[i + 1, j + 1]
            S[i, j] = s
            S[j, i] = s
    return S


@njit(cache=True)
def _condense(A, bv, cv, dinv, q, r, n):  # pragma: no cover - compiled
    """Dense QP 0.5 v'Hv + f'v + const of the scaled OCP at fixed (A, b, c).

    Depth in units of d_ref at the end of segment k: dd_k = g_k + sum_{j<=k} h_{k-j} v_j,
    with h_m = e1' A^m b and g the free response to the constant term.
    """
    h, g = _responses(A, bv, cv, dinv, n)
    H = _gram(h)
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
def _condense_lit(A, bv, cv, dinv, q, r, mask):  # pragma: no cover - compiled
    """Dense QP of the lit-segment form: block-diagonal over the lit runs.

    Every lit run [s, e) starts from x = 0 and v_{s-1} = 0 (u_min), so its depths
    depend on its own powers only: dd_k = g_{k-s} + sum_{s<=j<=k} h_{k-j} v_j. A run
    of length m has the Hessian block S_m[a, b] = sum_{k=max(a,b)}^{m-1} h_{k-a} h_{k-b},
    the bottom-right m x m corner of S_N, so S_N is built once (O(N^2)). Off segments
    get zero rows (they are fixed by their bounds).
    """
    n = mask.shape[0]
    h, g = _responses(A, bv, cv, dinv, n)
    S = _gram(h)
    H = np.zeros((n, n))
    f = np.zeros(n)
    const = 0.0
    i = 0
    while i < n:
        if not mask[i]:
            i += 1
            continue
        s0 = i
        while i < n and mask[i]:
            i += 1
        m = i - s0
        off = n - m
        for a in range(m):
            for b in range(m):
                H[s0 + a, s0 + b] = 2.0 * q * S[off + a, off + b]
        for k in range(m):
            e = g[k] - 1.0
            const += q * e * e
        for a in range(m):
            acc = 0.0
            for k in range(a, m):
                acc += h[k - a] * (g[k] - 1.0)
            f[s0 + a] = 2.0 * q * acc
        for a in range(m):
            H[s0 + a, s0 + a] += 2.0 * r * (2.0 if a < m - 1 else 1.0)
            if a + 1 < m:
                H[s0 + a, s0 + a + 1] -= 2.0 * r
                H[s0 + a + 1, s0 + a] -= 2.0 * r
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
    lit: np.ndarray | None = None,
) -> tuple[np.ndarray, int, int, float]:
    """Solve the scaled, condensed OCP (the scaling: :mod:`agents.mpc`).

    :param A: (2, 2) state matrix. :param bv: (2,) input vector per unit of v, in D.
    :param cv: (2,) constant term in D (includes B u_min). :param dinv: D / d_ref.
    :param lo: lower bounds of v (N,). :param hi: upper bounds of v (N,).
    :param x0: warm start (N,), copied.
    :param lit: laser-on set (bool (N,)) for the lit-segment form; None for the
        paper's form (the i = 0 term and every off segment charged).
    :return: (v, status code, iterations, objective value).
    """
    H, f, const = condensed(A, bv, cv, dinv, q, r, lo.shape[0], lit)
    v, status, it = _box_qp(H, f, lo, hi, np.array(x0, dtype=np.float64), max_iter, tol)
    obj = float(0.5 * v @ H @ v + f @ v + const)
    return v, int(status), int(it), obj



def condensed(A: np.ndarray, bv: np.ndarray, cv: np.ndarray, dinv: float, q: float, r: float,
              n: int, lit: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """(H, f, const) of the scaled, condensed OCP (arguments as :func:`solve_condensed`):
    what any dense QP solver is handed."""
    if lit is None:
        return _condense(A, bv, cv, dinv, q, r, n)
    return _condense_lit(A, bv, cv, dinv, q, r, np.asarray(lit, dtype=np.bool_))


@njit(cache=True)
def plan_layer(thetas, As, Bs, cs, theta, delta, mask, lit_form, power_min, power_span,
               depth_scale, target_depth, q, r, x0, max_iter, tol):  # pragma: no cover
    """The fast path's whole plan of one layer, in one compiled call.

    The model at ``theta`` (K) from its knots (``thetas`` (K,), ``As`` (K, 2, 2),
    ``Bs``, ``cs`` (K, 2), SI) plus the bias ``delta`` (m) on the depth equation,
    scaled (:mod:`agents.mpc`: v = (u - u_min) / span, z = x / D with D =
    ``depth_scale``), condensed and solved by :func:`_box_qp` from the warm start
    ``x0``; then the powers (W, 0 where ``mask`` is off, clipped to the bounds) and
    the model's depth under them.

    :return: (u (N,) W, v (N,), predicted depth (N,) m, cost (the OCP's, -), status
        code, iterations, clamped).
    """
    n = mask.shape[0]
    A, B, c, clamped = model_at(thetas, As, Bs, cs, theta)
    c[0] += delta
    bv = np.empty(2)
    cv = np.empty(2)
    for a in range(2):
        bv[a] = B[a] * (power_span / depth_scale)
        cv[a] = (B[a] * power_min + c[a]) / depth_scale
    dinv = depth_scale / target_depth
    off = -power_min / power_span
    lo = np.empty(n)
    hi = np.empty(n)
    for i in range(n):
        lo[i] = 0.0 if mask[i] else off
        hi[i] = 1.0 if mask[i] else off
    if lit_form:
        H, f, const = _condense_lit(A, bv, cv, dinv, q, r, mask)
    else:
        H, f, const = _condense(A, bv, cv, dinv, q, r, n)
    v, status, it = _box_qp(H, f, lo, hi, x0.copy(), max_iter, tol)
    obj = const
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += H[i, j] * v[j]
        obj += 0.5 * v[i] * acc + f[i] * v[i]
    u = np.empty(n)
    for i in range(n):
        if mask[i]:
            u[i] = min(max(power_min + power_span * v[i], power_min), power_min + power_span)
        else:
            u[i] = 0.0
    depth = depth_run(A, B, c, u, mask, lit_form)
    return u, v, depth, obj, status, it, clamped
