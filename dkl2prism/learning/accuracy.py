"""Learning accuracy against the true dynamics (paper's Table II, plus calibration figures).

For one action a and test states x_k uniform on X (k = 1..N), with posterior mean μ and latent
variance σ² per output dimension:

    err_mu          = max_k ‖μ(x_k) − f(x_k, a)‖₂
    err_sigma       = max_k (Σ_j σ_j²(x_k))^{1/2}              (the trace of the diagonal covariance)
    z_kj            = |μ_j(x_k) − f_j(x_k, a)| / σ_j(x_k)
    coverage_2sigma = share of (k, j) with z_kj ≤ 2                (0.954 for a calibrated Gaussian)

and the z quantiles z50, z95, z99 and z_max.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from dkl2prism.config import Task
from dkl2prism.data import simulate, split_for_task
from dkl2prism.errors import ConfigError
from dkl2prism.learning.calibration import calibrate_action
from dkl2prism.learning.model import LearnedModel, train_model
from dkl2prism.report import ProgressCallback
from dkl2prism.systems import System


def accuracy_report(model: LearnedModel, system: System, action: int, n_test: int = 100_000,
                    seed: int = 1, var_floor: np.ndarray | None = None) -> dict[str, Any]:
    """Accuracy of ``model`` for ``action`` on n_test states uniform on X (module docstring).

    ``var_floor`` (n,), if given, is added to the model's variance (the proposed additive calibration,
    calibration.py)."""
    if not system.has_simulator:
        raise ConfigError(f"system '{system.name}' has no simulator: accuracy against f needs the true "
                          "dynamics")
    if n_test <= 0:
        raise ConfigError(f"n_test must be positive, got {n_test}")
    x, f = _test_points(system, action, n_test, seed)
    mu, var = model.predict(x, action)
    if var_floor is not None:
        var = var + np.asarray(var_floor, dtype=np.float64)[None, :]
    return _figures(model, action, mu, var, f)


def _test_points(system: System, action: int, n_test: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    X = system.state_space
    x = np.random.default_rng(seed).uniform(X.lower, X.upper, size=(n_test, system.dim))
    return x, system.mean_step(x, action)


def _figures(model: LearnedModel, action: int, mu: np.ndarray, var: np.ndarray, f: np.ndarray
             ) -> dict[str, Any]:
    err = np.abs(mu - f)
    sigma = np.sqrt(var)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(sigma > 0, err / sigma, np.where(err > 0, np.inf, 0.0))
    zq = np.quantile(z, [0.5, 0.95, 0.99])
    return {
        "action": int(action),
        "action_name": model.action_names[action],
        "n_test": int(mu.shape[0]),
        "err_mu": float(np.max(np.linalg.norm(mu - f, axis=1))),
        "err_sigma": float(np.max(np.sqrt(np.sum(var, axis=1)))),
        "mean_err_mu": float(np.mean(np.linalg.norm(mu - f, axis=1))),
        "mean_err_sigma": float(np.mean(np.sqrt(np.sum(var, axis=1)))),
        "coverage_2sigma": float(np.mean(z <= 2.0)),
        "coverage_2sigma_per_dim": np.mean(z <= 2.0, axis=0).tolist(),
        "z50": float(zq[0]),
        "z95": float(zq[1]),
        "z99": float(zq[2]),
        "z_max": float(np.max(z)),
    }


def run_accuracy(task: Task, kinds: list[str], n_test: int = 100_000, seed: int = 1, action: int = 0,
                 progress: ProgressCallback | None = None) -> dict[str, dict[str, Any]]:
    """Simulate the task's data, train each kind and report calibrated and raw accuracy for ``action``.

    Returns {kind: {"err_mu", "err_sigma", "coverage_2sigma", "z_max", ..., "train_s", "inflation",
    "holdout_coverage", "calibrated_ok", "raw": {the same figures without calibration},
    "inflation_variant": {the same figures with a held-out inflation factor instead of the floor}}}.
    """
    system = task.system
    if not 0 <= action < system.n_actions:
        raise ConfigError(f"action {action} out of range 0..{system.n_actions - 1}")
    cfg = task.data
    data = simulate(system, cfg.n_per_action + cfg.n_holdout, task.seed)
    d_a, d_pred, d_hold = split_for_task(data, cfg.n_per_action, cfg.n_pred, cfg.n_holdout, task.seed)
    out: dict[str, dict[str, Any]] = {}
    for kind in kinds:
        mcfg = dataclasses.replace(task.with_model_kind(kind).model, calibrate=True)
        model = train_model(mcfg, system, d_a, d_pred, d_hold, task.seed, progress)
        # One prediction serves all three variants: they differ only in the variance's scale or floor.
        # The default calibration (applied in the model) is the additive floor; the inflation factor
        # (docs/calibration.md's simple fix) is recomputed on the same held-out set for comparison.
        x, f = _test_points(system, action, n_test, seed)
        mu, var_raw = model.uncalibrated().predict(x, action)
        raw = _figures(model, action, mu, var_raw, f)
        xh, yh = d_hold.for_action(action)
        mu_h, var_h = model.uncalibrated().predict(xh, action)
        infl = calibrate_action(yh - mu_h, var_h, system.noise_var, np.random.default_rng(seed)).inflation
        inflated = _figures(model, action, mu, var_raw * infl[None, :], f)
        floor = model.calibration.var_floor
        cal = _figures(model, action, mu, var_raw + (0.0 if floor is None else floor[action][None, :]), f)
        cal.update({
            "train_s": model.train_s,
            "inflation": infl.tolist(),
            "holdout_coverage": model.calibration.holdout_coverage[action].tolist(),
            "holdout_coverage_raw": model.calibration.holdout_coverage_raw[action].tolist(),
            "holdout_coverage_min_all_actions": float(model.calibration.holdout_coverage.min()),
            "holdout_msr": None if model.calibration.holdout_msr is None
            else model.calibration.holdout_msr[action].tolist(),
            "calibrated_ok": model.calibrated_ok,
            "network_mse": None if model.network_mse is None else model.network_mse[action].tolist(),
            "raw": raw,
            "inflation_variant": inflated,
            "var_floor": None if floor is None else floor[action].tolist(),
        })
        out[kind] = cal
    return out


def format_accuracy_table(results: dict[str, dict[str, Any]]) -> str:
    """A fixed-width table: err_mu, then err_sigma / 2σ coverage / max z raw, calibrated (the default
    additive floor) and with an inflation factor instead, the inflation factors, held-out coverage and
    training time."""
    head = (f"{'model':<8} {'err_mu':>7} | {'raw err_σ':>9} {'cov':>5} {'zmax':>6} | "
            f"{'cal err_σ':>9} {'cov':>5} {'zmax':>6} | {'inf err_σ':>9} {'cov':>5} {'zmax':>6} | "
            f"{'inflation':<18} {'hold cov':>8} {'ok':>3} {'train s':>7}")
    lines = [head, "-" * len(head)]

    def part(r: dict[str, Any] | None) -> str:
        if r is None:
            return f"{'-':>9} {'-':>5} {'-':>6}"
        return f"{r['err_sigma']:>9.4f} {r['coverage_2sigma']:>5.3f} {r['z_max']:>6.2f}"

    for kind, r in results.items():
        infl = ",".join(f"{c:.3g}" for c in r.get("inflation", []))
        hold = r.get("holdout_coverage", [float("nan")])
        lines.append(
            f"{kind:<8} {r['err_mu']:>7.4f} | {part(r.get('raw', r))} | {part(r)} | "
            f"{part(r.get('inflation_variant'))} | "
            f"{infl:<18} {min(hold):>8.3f} {'yes' if r.get('calibrated_ok', False) else 'NO':>3} "
            f"{r.get('train_s', float('nan')):>7.1f}"
        )
    return "\n".join(lines)
