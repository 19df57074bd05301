"""Held-out calibration: make the model's 2σ intervals honest (docs/calibration.md).

Naive DKL is over-confident: the network feature map places distant states next to each other, so the GP
believes it has data where it has none. The fix applied (``model.calibrate = true``), per action a and
output dimension j, is one *additive* variance floor v0_aj ≥ 0, var_aj(x) -> var_aj(x) + v0_aj, chosen on
held-out noisy samples (x_i, y_i) that neither the network nor the GP saw. It only ever widens the model.

A held-out target is y = f(x) + v with v ~ N(0, σ_v²) known, so a calibrated model predicts
y - μ(x) ~ N(0, var(x) + v0 + σ_v²). The floor is the larger of two held-out estimates:

    quantile: v0_i := max(0, (y_i - μ(x_i))² / 4 - σ_v² - var(x_i)),  v0_q = the ceil(q N)-th smallest v0_i
              (sample i is covered by the 2σ band at floor v0 iff v0 ≥ v0_i; q = 0.954, a Gaussian's 2σ mass);
    moment:   e_i := (y_i - μ(x_i))² - σ_v² - var(x_i),  v0_m = max(0, mean(e) + 2 sd(e) / sqrt(N)).

The moment estimate matters because the 2σ test on *noisy* targets is weak when var ≪ σ_v²: a quantile
of e + v is dominated by the noise v, while the mean of (y - μ)² - σ_v² estimates E[(f - μ)²] without
bias (the known noise is subtracted exactly); the 2-standard-error margin makes it an upper confidence
bound. Why an additive floor fits DKL: its error is mostly the frozen network's own error g(x) - f(x),
which the GP cannot see (in feature space the training points are dense, so the posterior variance is
small everywhere); that error has roughly constant size over X, an additive term.

Coverage is recorded honestly, by two-fold cross-fitting: the held-out set is split in two halves, the
floor is chosen on one half and the coverage measured on the other (and vice versa); the recorded
coverage is the mean of the two out-of-fold shares. The floor actually stored is chosen on the whole set.
A model whose cross-fitted coverage is below ``ModelConfig.coverage_required`` in any (action, dim) is
flagged (``calibrated_ok = False``); the run warns loudly.

Measured and not applied: one multiplicative inflation factor c_aj ≥ 1 on the latent variance, the first
fix tried (the smallest c covering the nominal share, c_i := ((y_i - μ(x_i))² / 4 - σ_v²) / var(x_i)). It
looked honest on noisy held-out data but not against the true f (Dubins S-DKL 0.907, 5D S-DKL 0.834
coverage; 2D S-DKL, action 0, 50,000 test points: inflation err_σ 0.0296 / coverage 0.942, floor err_σ
0.0145 / coverage 0.967). :func:`calibrate_action` still computes it and its cross-fitted coverage for
comparison; the record's ``inflation`` field is all ones (model files keep that field).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

NOMINAL_COVERAGE = 0.9545  # P(|N(0,1)| ≤ 2)
MAX_INFLATION = 1e6


@dataclass(frozen=True)
class CalibrationRecord:
    """Per (action, output dimension) the calibration applied and the held-out 2σ coverage."""

    inflation: np.ndarray  # (A, n) the multiplicative factor folded into var_scale: all ones (module docstring)
    holdout_coverage_raw: np.ndarray  # (A, n) held-out share covered by the uncalibrated model
    holdout_coverage: np.ndarray  # (A, n) cross-fitted held-out share covered by the model as calibrated
    n_holdout: np.ndarray  # (A,) held-out points per action
    coverage_required: float
    calibrated: bool  # was the variance floor applied (model.calibrate)
    var_floor: np.ndarray | None = None  # (A, n) the additive floor chosen on the held-out set (applied iff calibrated)
    holdout_coverage_floor: np.ndarray | None = None  # (A, n) cross-fitted coverage with the floor
    # (A, n) mean of (y - μ)² / (var + floor + σ_v²) on the held-out set: ≈ 1 when honest, > 1 over-confident.
    # Unlike the 2σ share it is not blinded by the noise when var ≪ σ_v² (see moment_floor).
    holdout_msr: np.ndarray | None = None

    @property
    def calibrated_ok(self) -> bool:
        return bool(np.all(self.holdout_coverage >= self.coverage_required))

    def to_json(self) -> dict[str, object]:
        return {
            "inflation": self.inflation.tolist(),
            "holdout_coverage_raw": self.holdout_coverage_raw.tolist(),
            "holdout_coverage": self.holdout_coverage.tolist(),
            "n_holdout": self.n_holdout.tolist(),
            "coverage_required": self.coverage_required,
            "calibrated": self.calibrated,
            "var_floor": None if self.var_floor is None else self.var_floor.tolist(),
            "holdout_coverage_floor": None if self.holdout_coverage_floor is None
            else self.holdout_coverage_floor.tolist(),
            "holdout_msr": None if self.holdout_msr is None else self.holdout_msr.tolist(),
        }

    @staticmethod
    def from_json(d: dict[str, object]) -> CalibrationRecord:
        return CalibrationRecord(
            inflation=np.asarray(d["inflation"], dtype=np.float64),
            holdout_coverage_raw=np.asarray(d["holdout_coverage_raw"], dtype=np.float64),
            holdout_coverage=np.asarray(d["holdout_coverage"], dtype=np.float64),
            n_holdout=np.asarray(d["n_holdout"], dtype=np.int64),
            coverage_required=float(d["coverage_required"]),  # type: ignore[arg-type]
            calibrated=bool(d["calibrated"]),
            var_floor=_opt_array(d.get("var_floor")),
            holdout_coverage_floor=_opt_array(d.get("holdout_coverage_floor")),
            holdout_msr=_opt_array(d.get("holdout_msr")),
        )


def _opt_array(v: object) -> np.ndarray | None:
    return None if v is None else np.asarray(v, dtype=np.float64)


def required_inflation(resid: np.ndarray, var: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """c_i per sample and dimension (N, n): the smallest c that covers sample i (module docstring)."""
    excess = resid**2 / 4.0 - noise_var[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(excess <= 0.0, 0.0, excess / var)
    return np.where((excess > 0.0) & (var <= 0.0), np.inf, c)


def inflation_for(c_i: np.ndarray, target: float = NOMINAL_COVERAGE) -> np.ndarray:
    """Smallest c ≥ 1 per column with share(c_i ≤ c) ≥ target (the ceil(target N)-th order statistic)."""
    n = c_i.shape[0]
    k = min(n, int(np.ceil(target * n))) - 1
    c = np.partition(c_i, k, axis=0)[k]
    return np.clip(c, 1.0, MAX_INFLATION)


def coverage_at(c_i: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Share per column of samples covered at inflation c."""
    return np.mean(c_i <= c[None, :], axis=0)


@dataclass(frozen=True)
class ActionCalibration:
    """Calibration figures of one action, each (n,)."""

    inflation: np.ndarray
    coverage_raw: np.ndarray
    coverage: np.ndarray  # cross-fitted, with the inflation
    var_floor: np.ndarray
    coverage_floor: np.ndarray  # cross-fitted, with the additive floor
    msr: np.ndarray  # mean (y - μ)² / (c var + σ_v²) with the inflation c


def mean_standardised_square(resid: np.ndarray, var: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """mean_i r_i² / (var_i + σ_v²) per column (var already including any calibration)."""
    return np.mean(resid**2 / (var + noise_var[None, :]), axis=0)


def required_floor(resid: np.ndarray, var: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """v0_i per sample and dimension (N, n): the smallest additive floor that covers sample i."""
    return np.maximum(0.0, resid**2 / 4.0 - noise_var[None, :] - var)


def floor_for(v_i: np.ndarray, target: float = NOMINAL_COVERAGE) -> np.ndarray:
    """Smallest v0 ≥ 0 per column with share(v0_i ≤ v0) ≥ target."""
    n = v_i.shape[0]
    k = min(n, int(np.ceil(target * n))) - 1
    return np.partition(v_i, k, axis=0)[k]


def moment_floor(resid: np.ndarray, var: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """Upper confidence bound on E[(f - μ)² - var]: mean + 2 standard errors of r² - σ_v² - var, ≥ 0."""
    e = resid**2 - noise_var[None, :] - var
    n = e.shape[0]
    se = e.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(e.shape[1])
    return np.maximum(0.0, e.mean(axis=0) + 2.0 * se)


def proposed_floor(resid: np.ndarray, var: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """The additive floor: max of the quantile and the moment estimates (module docstring)."""
    return np.maximum(floor_for(required_floor(resid, var, noise_var)), moment_floor(resid, var, noise_var))


def _cross_fit(resid: np.ndarray, var: np.ndarray, noise_var: np.ndarray, perm: np.ndarray,
               choose: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
               needed: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """Mean of the two out-of-fold shares: choose on one half, measure on the other."""
    half = resid.shape[0] // 2
    if half == 0:
        return coverage_at(needed(resid, var, noise_var), choose(resid, var, noise_var))
    shares = []
    for fit, test in ((perm[:half], perm[half:]), (perm[half:], perm[:half])):
        level = choose(resid[fit], var[fit], noise_var)
        shares.append(coverage_at(needed(resid[test], var[test], noise_var), level))
    return 0.5 * (shares[0] + shares[1])


def _inflation(resid: np.ndarray, var: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    return inflation_for(required_inflation(resid, var, noise_var))


def calibrate_action(resid: np.ndarray, var: np.ndarray, noise_var: np.ndarray, rng: np.random.Generator
                     ) -> ActionCalibration:
    """Inflation, raw and cross-fitted coverage, and the proposed floor for one action."""
    c_i = required_inflation(resid, var, noise_var)
    perm = rng.permutation(c_i.shape[0])
    c = inflation_for(c_i)
    return ActionCalibration(
        inflation=c,
        coverage_raw=coverage_at(c_i, np.ones(c_i.shape[1])),
        coverage=_cross_fit(resid, var, noise_var, perm, _inflation, required_inflation),
        var_floor=proposed_floor(resid, var, noise_var),
        coverage_floor=_cross_fit(resid, var, noise_var, perm, proposed_floor, required_floor),
        msr=mean_standardised_square(resid, c[None, :] * var, noise_var),
    )
