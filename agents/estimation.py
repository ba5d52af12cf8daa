"""Offset-free estimation: a Kalman filter on the depth bias of the LPV model.

The model-based agents (:mod:`agents.model_agent`) plan a layer on the LPV model
plus a disturbance delta (m) on its depth equation, x^{i+1} = A x^i + B u^i + c +
[delta, 0]. After a layer is printed, the least-squares delta that explains the
measured depths on its lit segments (:func:`bias_measurement`) is one noisy
measurement m_k of the bias. The bias is modelled as a random walk seen through
white noise (the local-level model),

    delta_{k+1} = delta_k + w_k,   w_k ~ N(0, q)      (the plant drifts from the model)
    m_k         = delta_k + v_k,   v_k ~ N(0, r)      (one layer's scatter)

with delta_0 ~ N(0, p0) before the first measurement used. The scalar Kalman
filter of this model (:class:`BiasKalman`) has a gain that starts near
p0 / (p0 + r) (a large prior mismatch is taken in at once) and settles at the
steady-state gain of q / r; with q = 0 it is the running mean of the
measurements. The three variances are not tuning knobs: :func:`fit_bias_noise`
takes q and r by maximum likelihood from the measurement sequences of prints
(``scripts/studies/estimator_noise.py``) and p0 from the biases that plausible
mismatches produce; the shipped model carries the figures in its metadata
(``bias_noise``) and docs/control.md quotes them.

The first ``skip_layers`` printed layers (default 1: the first layer, printed on
the cold substrate) are not used: on a mismatched plant the first layer's bias
understates the later layers' (by 0.3-2.1 um in the study; on the matching plant it
does not differ, -0.03 +- 0.95 um), so using it would pull every later plan toward
the cold substrate's transient.

The noise is taken as one r for every layer, although a least-squares bias over
fewer lit segments (the overhang's lower layers) scatters more: the within-layer
scatter is correlated along the track, so the 1 / (number of segments) scaling of
independent samples would overstate the difference.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from agents.lpv.fast import bias_ls


@dataclass(frozen=True)
class BiasNoise:
    """Noise figures of the bias model (m: the bias delta is a depth per segment on the
    model's depth equation, see the module docstring).

    :param measurement_std: sqrt(r), the scatter of one layer's bias measurement, m.
    :param process_std: sqrt(q), the drift of the bias from one layer to the next, m.
    :param prior_std: sqrt(p0), the spread of the bias before any measurement, m.
    :param skip_layers: printed layers not used as measurements (the first ones).
    :param source: where the figures come from (a study and its data).
    """

    measurement_std: float
    process_std: float
    prior_std: float
    skip_layers: int = 1
    source: str = ""

    def __post_init__(self) -> None:
        for name in ("measurement_std", "process_std", "prior_std"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v >= 0.0):
                raise ValueError(f"BiasNoise.{name}={v!r} must be a finite number >= 0 (m)")
        if self.measurement_std == 0.0:
            raise ValueError("BiasNoise.measurement_std must be positive (a noiseless "
                             "measurement makes the filter deadbeat; say so with a tiny r)")
        if isinstance(self.skip_layers, bool) or not isinstance(self.skip_layers, int) \
                or self.skip_layers < 0:
            raise ValueError(f"BiasNoise.skip_layers={self.skip_layers!r} must be an "
                             "integer >= 0")

    @property
    def steady_gain(self) -> float:
        """The filter's steady-state gain (-): the positive root of K^2 r = q (1 - K)
        expressed through P, P = (q + sqrt(q^2 + 4 q r)) / 2, K = P / (P + r)."""
        q, r = self.process_std**2, self.measurement_std**2
        p = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
        return p / (p + r)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "bias_noise") -> BiasNoise:
        """From :meth:`to_dict`'s form; ``ValueError`` naming ``where`` and the field."""
        if not isinstance(d, Mapping):
            raise ValueError(f"{where} must be a JSON object, got {type(d).__name__}")
        unknown = sorted(set(d) - {"measurement_std", "process_std", "prior_std",
                                   "skip_layers", "source"})
        if unknown:
            raise ValueError(f"{where}: unknown fields {unknown}")
        try:
            return cls(**dict(d))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None


DEFAULT_NOISE = BiasNoise(measurement_std=1.5e-6, process_std=0.0, prior_std=2.1e-6,
                          skip_layers=1,
                          source="the shipped thermal dx = 7 um model's figures, rounded "
                                 "(docs/figures/estimator_noise.json), for a model without "
                                 "bias_noise metadata")
"""Used when a model's metadata carries no ``bias_noise`` (models fitted in memory)."""


class BiasKalman:
    """Scalar Kalman filter of the local-level bias model (module docstring).

    ``estimate`` (m) is the bias the next plan uses, ``variance`` (m^2) its
    uncertainty; :meth:`update` takes one layer's measurement.
    """

    def __init__(self, noise: BiasNoise):
        if not isinstance(noise, BiasNoise):
            raise TypeError(f"noise must be a BiasNoise, got {type(noise).__name__}")
        self.noise = noise
        self.reset()

    def reset(self) -> None:
        """Back to the prior: estimate 0, variance p0."""
        self.estimate = 0.0
        self.variance = self.noise.prior_std**2
        self.n_updates = 0
        self.last_gain = 0.0

    def update(self, measured: float) -> float:
        """Take one measurement (m); returns the gain used (-)."""
        if not math.isfinite(measured):
            raise ValueError(f"bias measurement {measured!r} is not finite")
        r = self.noise.measurement_std**2
        gain = self.variance / (self.variance + r)
        self.estimate += gain * (measured - self.estimate)
        # P r / (P + r) is (1 - K) P without its cancellation when P >> r;
        # then predict to the next layer: the random walk adds q
        self.variance = self.variance * r / (self.variance + r) + self.noise.process_std**2
        self.n_updates += 1
        self.last_gain = gain
        return gain


def bias_measurement(A: np.ndarray, B: np.ndarray, c: np.ndarray, power: np.ndarray,
                     depth: np.ndarray, mask: np.ndarray, lit_form: bool = True
                     ) -> float | None:
    """The least-squares bias delta (m) that explains one layer: with s_i the depth
    response to a unit delta and r_i the measured minus the predicted depth on the lit
    segments, delta = sum s_i r_i / sum s_i^2. None if no segment is lit.

    :param A, B, c: the model at the layer's theta (-, m/W, m).
    :param power: applied powers (W, (N,)); :param depth: measured depths (m, (N,)).
    :param mask: the layer's lit segments (bool (N,)).
    :param lit_form: each lit run starts from x = 0 (the lit-segment form).
    """
    value, ok = bias_ls(np.ascontiguousarray(A, dtype=np.float64),
                        np.ascontiguousarray(B, dtype=np.float64),
                        np.ascontiguousarray(c, dtype=np.float64),
                        np.ascontiguousarray(power, dtype=np.float64),
                        np.ascontiguousarray(depth, dtype=np.float64),
                        np.ascontiguousarray(mask, dtype=np.bool_), bool(lit_form))
    return float(value) if ok else None


# --------------------------------------------------------------------------- fitting


def local_level_loglik(sequences: Sequence[np.ndarray], q: float, r: float,
                       p0: float) -> float:
    """Gaussian log-likelihood of measurement sequences (m, one array per print, NaN
    entries skipped) under the local-level model (prediction-error decomposition)."""
    total = 0.0
    for seq in sequences:
        est, var = 0.0, p0
        for m in np.asarray(seq, dtype=float):
            if not math.isfinite(m):
                var += q
                continue
            s = var + r
            e = m - est
            total += -0.5 * (math.log(2.0 * math.pi * s) + e * e / s)
            k = var / s
            est += k * e
            var = (1.0 - k) * var + q
    return total


def fit_bias_noise(sequences: Sequence[np.ndarray], prior_std: float, skip_layers: int = 1,
                   source: str = "") -> tuple[BiasNoise, dict[str, Any]]:
    """q and r by maximum likelihood from bias measurement sequences; p0 given.

    :param sequences: per print, the bias measurement (m) of each layer used (the
        first ``skip_layers`` already left out).
    :param prior_std: sqrt(p0), m: the spread of the bias the plausible mismatches give.
    :return: the noise figures and a report (log-likelihood at the optimum and at
        q = 0, the likelihood-ratio statistic for q > 0, sample counts).
    """
    from scipy.optimize import minimize

    seqs = [np.asarray(s, dtype=float) for s in sequences]
    flat = np.concatenate([s[np.isfinite(s)] for s in seqs]) if seqs else np.zeros(0)
    if flat.size < 4:
        raise ValueError(f"fit_bias_noise needs at least 4 measurements, got {flat.size}")
    p0 = float(prior_std) ** 2
    scale = float(np.std(flat)) or 1e-7

    def nll(z):
        return -local_level_loglik(seqs, math.exp(z[0]) * scale**2,
                                   math.exp(z[1]) * scale**2, p0)

    best = None
    for z0 in ([-4.0, 0.0], [-1.0, -1.0], [-8.0, 0.0]):
        res = minimize(nll, z0, method="Nelder-Mead",
                       options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 2000})
        if best is None or res.fun < best.fun:
            best = res
    q = math.exp(best.x[0]) * scale**2
    r = math.exp(best.x[1]) * scale**2
    if q < 1e-8 * r:  # the optimum is the boundary q = 0 (no drift); say so exactly
        q = 0.0
    # q -> 0 is the boundary: compare with the best constant-bias model
    res0 = minimize(lambda z: -local_level_loglik(seqs, 0.0, math.exp(z[0]) * scale**2, p0),
                    [0.0], method="Nelder-Mead")
    noise = BiasNoise(measurement_std=math.sqrt(r), process_std=math.sqrt(q),
                      prior_std=float(prior_std), skip_layers=int(skip_layers), source=source)
    report = {"loglik": float(-best.fun), "loglik_q0": float(-res0.fun),
              "r_q0": float(math.exp(res0.x[0]) * scale**2),
              "likelihood_ratio": float(2.0 * (res0.fun - best.fun)),
              "n_sequences": len(seqs), "n_measurements": int(flat.size),
              "steady_gain": noise.steady_gain}
    return noise, report


__all__ = ["DEFAULT_NOISE", "BiasKalman", "BiasNoise", "bias_measurement", "fit_bias_noise",
           "local_level_loglik"]
