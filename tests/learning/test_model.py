"""Learned models (learning/): shapes, determinism, save/load, posterior formulas, accuracy and calibration,
and the small trained model shipped in models/ (it loads, is calibrated and predicts sensibly)."""

from __future__ import annotations

import dataclasses
import json

import gpytorch
import numpy as np
import pytest
import torch
from torch import nn

from dkl2prism.config import MODEL_KINDS, ModelConfig, load_task
from dkl2prism.data import simulate, split_for_task
from dkl2prism.errors import CalibrationWarning, ConfigError, DataError, RunDirError
from dkl2prism.learning import accuracy_report, format_accuracy_table, load_model, train_model
from dkl2prism.learning.calibration import (
    calibrate_action,
    coverage_at,
    floor_for,
    inflation_for,
    moment_floor,
    required_floor,
    required_inflation,
)
from dkl2prism.learning.gp import GPHyper, make_batch_gp, posterior_arrays
from dkl2prism.learning.networks import train_networks
from dkl2prism.systems import load_system
from tests.paths import ROOT

FAST = ModelConfig(kind="s-dkl", hidden=(32, 32), epochs=40, batch_size=64, gp_steps=60, gp_lr=0.1)


@pytest.fixture(scope="module")
def sys2d():
    return load_system(ROOT / "models" / "sys2d.py")


@pytest.fixture(scope="module")
def splits(sys2d):
    data = simulate(sys2d, 600 + 400, seed=3)
    return split_for_task(data, 600, 60, 400, seed=3)


@pytest.fixture(scope="module")
def trained(sys2d, splits):
    """One small model of every kind (shared by the cheap tests)."""
    return {kind: train_model(dataclasses.replace(FAST, kind=kind), sys2d, *splits, seed=0)
            for kind in MODEL_KINDS}


# --------------------------------------------------------------------------------------------------
# Structure


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_shapes_and_contract(trained, sys2d, kind):
    m = trained[kind]
    assert m.kind == kind and m.n_actions == 4 and m.dim == 2
    x = np.random.default_rng(0).uniform(-2, 2, size=(37, 2))
    for a in range(4):
        mu, var = m.predict(x, a)
        assert mu.shape == (37, 2) and var.shape == (37, 2)
        assert mu.dtype == np.float64 and var.dtype == np.float64
        assert np.all(var >= 0) and np.all(np.isfinite(mu))
        ap = m.actions[a]
        assert (ap.network is None) == (kind == "gp")
        if ap.network is not None:
            assert all(isinstance(layer, nn.Linear | nn.ReLU) for layer in ap.network)
            assert not any(p.requires_grad for p in ap.network.parameters())
        for j, dp in enumerate(ap.dims):
            expect = "state" if kind in ("gp", "nngp", "nngp-l") else ("net_all" if "f-" in kind else "net_j")
            assert dp.kernel_input == expect and dp.dim == j
            assert dp.mean_net == kind.startswith("nngp")
            assert dp.z_train.shape == (60, 1 if expect == "net_j" else 2)
            # var_scale = out_scale^2 * c with c ≥ 1 and var_floor ≥ 0 (calibration never tightens)
            c = dp.var_scale / dp.out_scale**2
            assert c == pytest.approx(m.calibration.inflation[a, j]) and c >= 1.0
            assert dp.var_floor >= 0.0


def test_limited_networks_see_only_d_pred(sys2d, splits):
    """An -l network trained on D_pred equals a network trained directly on D_pred's points."""
    d_a, d_pred, d_hold = splits
    m = train_model(dataclasses.replace(FAST, kind="s-dkl-l"), sys2d, d_a, d_pred, d_hold, seed=5)
    xs = [d_pred.for_action(a)[0] for a in range(4)]
    ys = [d_pred.for_action(a)[1] for a in range(4)]
    # the -l kind runs as many optimiser steps as the full kind: epochs scaled by |D_a| / |D_pred| batches
    bs = FAST.batch_size
    epochs = FAST.epochs * (-(-len(d_a.for_action(0)[0]) // bs)) // (-(-len(xs[0]) // bs))
    nets, _ = train_networks(xs, ys, FAST.hidden, epochs, FAST.batch_size, FAST.lr, seed=5,
                             linear_part=FAST.linear_part)
    x = torch.as_tensor(np.random.default_rng(1).uniform(-2, 2, (50, 2)))
    with torch.no_grad():
        for a in range(4):
            assert torch.allclose(m.actions[a].network(x), nets[a](x))


def test_folded_network_matches_standardised_training_target():
    """The stored network maps raw x to raw x+: on an affine map it learns the map itself."""
    rng = np.random.default_rng(0)
    x = rng.uniform([0, -1], [10, 1], size=(400, 2))
    y = x @ np.array([[1.0, 0.2], [0.5, 1.0]]) + np.array([3.0, -2.0])
    nets, mse = train_networks([x], [y], (16,), epochs=300, batch_size=50, lr=3e-3, seed=0)
    with torch.no_grad():
        pred = nets[0](torch.as_tensor(x)).numpy()
    assert np.max(np.abs(pred - y)) < 0.1 * np.abs(y).max()
    assert mse.shape == (1, 2)


def test_determinism(sys2d, splits):
    cfg = dataclasses.replace(FAST, epochs=20, gp_steps=30)
    m1 = train_model(cfg, sys2d, *splits, seed=11)
    m2 = train_model(cfg, sys2d, *splits, seed=11)
    m3 = train_model(cfg, sys2d, *splits, seed=12)
    x = np.random.default_rng(2).uniform(-2, 2, size=(200, 2))
    for a in range(4):
        mu1, v1 = m1.predict(x, a)
        mu2, v2 = m2.predict(x, a)
        assert np.array_equal(mu1, mu2) and np.array_equal(v1, v2)
    assert not np.array_equal(m1.predict(x, 0)[0], m3.predict(x, 0)[0])


@pytest.mark.parametrize("kind", ["gp", "nngp", "s-dkl", "f-dkl-l"])
def test_save_load_round_trip(trained, tmp_path, kind):
    m = trained[kind]
    path = m.save(tmp_path / "model")
    m.save(tmp_path / "model")  # overwriting an existing directory works
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp dirs left behind
    back = load_model(path)
    assert back.kind == m.kind and back.action_names == m.action_names
    assert np.array_equal(back.calibration.inflation, m.calibration.inflation)
    assert back.calibrated_ok == m.calibrated_ok
    x = np.random.default_rng(3).uniform(-2.5, 2.5, size=(300, 2))
    for a in range(4):
        mu, var = m.predict(x, a)
        mu2, var2 = back.predict(x, a)
        assert np.array_equal(mu, mu2) and np.array_equal(var, var2)


def test_load_errors(trained, tmp_path):
    with pytest.raises(RunDirError, match="does not exist"):
        load_model(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDirError, match="manifest.json is missing"):
        load_model(tmp_path / "empty")
    path = trained["s-dkl"].save(tmp_path / "m")
    (path / "net_0.pt").write_bytes(b"garbage")
    with pytest.raises(RunDirError, match="corrupt"):
        load_model(path)
    path = trained["gp"].save(tmp_path / "m2")
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(RunDirError, match="corrupt"):
        load_model(path)
    man = trained["gp"].save(tmp_path / "m3") / "manifest.json"
    d = json.loads(man.read_text())
    d["version"] = 999
    man.write_text(json.dumps(d))
    with pytest.raises(RunDirError, match="version"):
        load_model(man.parent)


def test_bad_inputs(sys2d, splits):
    d_a, d_pred, d_hold = splits
    with pytest.raises(ConfigError, match="kind"):
        train_model(dataclasses.replace(FAST, kind="dkl"), sys2d, d_a, d_pred, d_hold, seed=0)
    with pytest.raises(ConfigError, match="hidden"):
        train_model(dataclasses.replace(FAST, hidden=()), sys2d, d_a, d_pred, d_hold, seed=0)
    no_hold = dataclasses.replace(d_hold, x=d_hold.x[d_hold.u != 2], u=d_hold.u[d_hold.u != 2],
                                  y=d_hold.y[d_hold.u != 2])
    with pytest.raises(DataError, match="held-out"):
        train_model(FAST, sys2d, d_a, d_pred, no_hold, seed=0)
    m = train_model(dataclasses.replace(FAST, kind="gp", gp_steps=5), sys2d, d_a, d_pred, d_hold, seed=0)
    with pytest.raises(DataError, match="shape"):
        m.predict(np.zeros((3, 3)), 0)
    with pytest.raises(ConfigError, match="out of range"):
        m.predict(np.zeros((3, 2)), 7)


# --------------------------------------------------------------------------------------------------
# The posterior formulas


def test_posterior_matches_gpytorch_prediction():
    """Our float64 alpha/Cholesky posterior equals gpytorch's exact prediction with the same hypers."""
    rng = np.random.default_rng(4)
    z = rng.uniform(-1, 1, size=(2, 30, 3))
    t = np.sin(3 * z[..., 0]) + 0.1 * rng.normal(size=(2, 30))
    model, likelihood = make_batch_gp(z, t, np.array([0.05, 0.2]))
    with torch.no_grad():
        model.covar_module.base_kernel.lengthscale = torch.tensor([[[0.4]], [[0.9]]], dtype=torch.float64)
        model.covar_module.outputscale = torch.tensor([1.3, 0.7], dtype=torch.float64)
    model.eval()
    likelihood.eval()
    zs = rng.uniform(-1.2, 1.2, size=(2, 25, 3))
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
        out = model(torch.as_tensor(zs))
        g_mean, g_var = out.mean.numpy(), out.variance.numpy()
    from dkl2prism.learning.posterior import DimPosterior

    for b in range(2):
        h = GPHyper(lengthscale=[0.4, 0.9][b], outputscale=[1.3, 0.7][b],
                    noise=float(likelihood.noise.detach().reshape(-1)[b]))
        alpha, chol = posterior_arrays(z[b], t[b], h)
        dp = DimPosterior(kernel_input="state", dim=0, z_train=z[b], alpha=alpha, chol=chol,
                          lengthscale=h.lengthscale, outputscale=h.outputscale, noise=h.noise,
                          out_shift=0.0, out_scale=1.0, var_scale=1.0)
        mu, var = dp.predict_from_kernel_input(zs[b])
        np.testing.assert_allclose(mu, g_mean[b], rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(var, g_var[b], rtol=1e-5, atol=1e-8)


def test_posterior_hand_case():
    """One training point: mean = s2 e^{-d²/2l²} y/(s2+s_n), var = s2 - (s2 e^{-d²/2l²})²/(s2+s_n)."""
    h = GPHyper(lengthscale=0.5, outputscale=2.0, noise=0.5)
    alpha, chol = posterior_arrays(np.array([[0.0]]), np.array([1.5]), h)
    assert alpha[0] == pytest.approx(1.5 / 2.5) and chol[0, 0] == pytest.approx(np.sqrt(2.5))
    from dkl2prism.learning.posterior import DimPosterior

    dp = DimPosterior(kernel_input="net_j", dim=0, z_train=np.array([[0.0]]), alpha=alpha, chol=chol,
                      lengthscale=0.5, outputscale=2.0, noise=0.5, out_shift=1.0, out_scale=3.0,
                      var_scale=9.0 * 2)
    k = 2.0 * np.exp(-(0.3**2) / (2 * 0.25))
    mu, var = dp.predict_from_kernel_input(np.array([[0.3]]))
    assert mu[0] == pytest.approx(1.0 + 3.0 * k * 1.5 / 2.5)
    assert var[0] == pytest.approx(18.0 * (2.0 - k * k / 2.5))


@pytest.mark.parametrize("kind", ["nngp", "s-dkl", "f-dkl"])
def test_model_prediction_equals_hand_assembled_formula(trained, kind):
    """LearnedModel.predict is exactly the posterior.py formula, assembled here from the stored arrays."""
    m = trained[kind]
    x = np.random.default_rng(5).uniform(-2, 2, size=(40, 2))
    for a in (0, 3):
        ap = m.actions[a]
        with torch.no_grad():
            g = ap.network(torch.as_tensor(x)).numpy()
        mu, var = m.predict(x, a)
        for j, dp in enumerate(ap.dims):
            z = {"state": x, "net_all": g, "net_j": g[:, j : j + 1]}[dp.kernel_input]
            d2 = ((z[:, None, :] - dp.z_train[None, :, :]) ** 2).sum(-1)
            k = dp.outputscale * np.exp(-d2 / (2 * dp.lengthscale**2))
            kk = dp.outputscale * np.exp(
                -((dp.z_train[:, None, :] - dp.z_train[None, :, :]) ** 2).sum(-1) / (2 * dp.lengthscale**2)
            ) + dp.noise * np.eye(len(dp.z_train))
            t_train = kk @ dp.alpha  # the standardised targets alpha was solved from
            t_mean = k @ np.linalg.solve(kk, t_train)
            expect_mu = dp.out_shift + dp.out_scale * t_mean + (g[:, j] if dp.mean_net else 0.0)
            quad = np.einsum("ij,ij->i", k, np.linalg.solve(kk, k.T).T)
            expect_var = dp.var_scale * np.maximum(dp.outputscale - quad, 0) + dp.var_floor
            np.testing.assert_allclose(mu[:, j], expect_mu, rtol=1e-7, atol=1e-9)
            np.testing.assert_allclose(var[:, j], expect_var, rtol=1e-5, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# Calibration maths


def test_required_inflation_hand_case():
    resid = np.array([[0.0], [0.3], [0.5], [1.0]])
    var = np.array([[1.0], [0.01], [0.02], [0.0]])
    c = required_inflation(resid, var, np.array([0.01]))
    # (0.09/4 - 0.01)/0.01 = 1.25; (0.25/4 - 0.01)/0.02 = 2.625; var 0 and excess > 0 -> inf
    np.testing.assert_allclose(c[:3, 0], [0.0, 1.25, 2.625])
    assert np.isinf(c[3, 0])
    # the boundary case is covered at exactly c_i: |r| = 2 sqrt(c var + s_v^2)
    assert 0.3 == pytest.approx(2 * np.sqrt(1.25 * 0.01 + 0.01))


def test_inflation_reaches_nominal_share():
    rng = np.random.default_rng(0)
    c_i = rng.exponential(3.0, size=(1000, 3))
    c = inflation_for(c_i, 0.954)
    cov = coverage_at(c_i, c)
    assert np.all(cov >= 0.954)
    assert np.all(coverage_at(c_i, c * (1 - 1e-9)) < 0.954)  # the smallest such c
    assert np.all(inflation_for(np.zeros((50, 2))) == 1.0)  # never below 1


def test_calibration_restores_coverage_of_overconfident_gaussian():
    """Errors ~ N(0, 25 v): c ≈ 25 and the cross-fitted share is ≈ 0.954; an honest model keeps c ≈ 1."""
    rng = np.random.default_rng(1)
    n, nv = 4000, np.array([1e-4, 1e-4])
    var = rng.uniform(0.5e-4, 2e-4, size=(n, 2))
    resid = rng.normal(size=(n, 2)) * np.sqrt(25 * var + nv)
    cal = calibrate_action(resid, var, nv, rng)
    assert np.all(cal.coverage_raw < 0.85) and np.all(cal.coverage > 0.94)
    assert np.all((cal.inflation > 18) & (cal.inflation < 34))
    honest = rng.normal(size=(n, 2)) * np.sqrt(var + nv)
    cal1 = calibrate_action(honest, var, nv, rng)
    assert np.all(cal1.inflation < 1.6) and np.all(cal1.coverage_raw > 0.94)
    assert np.all(cal1.var_floor < 0.3 * var.mean())
    assert np.all(np.abs(cal1.msr - 1.0) < 0.1) and np.all(np.abs(cal.msr - 1.0) < 0.2)


def test_floor_restores_coverage_of_additive_error():
    """Errors with an extra constant variance 4e-4: the floor finds ≈ 4e-4 and covers ≈ 0.954."""
    rng = np.random.default_rng(2)
    n, nv = 6000, np.array([1e-4])
    var = rng.uniform(1e-6, 1e-5, size=(n, 1))
    resid = rng.normal(size=(n, 1)) * np.sqrt(var + 4e-4 + nv)
    cal = calibrate_action(resid, var, nv, rng)
    assert 2.5e-4 < cal.var_floor[0] < 6e-4
    assert cal.coverage_floor[0] > 0.94 and cal.coverage[0] > 0.94
    v_i = required_floor(resid, var, nv)
    assert np.mean(v_i <= floor_for(v_i)) >= 0.954
    assert np.all(cal.var_floor >= floor_for(v_i)) and np.all(cal.var_floor >= moment_floor(resid, var, nv))


def test_moment_floor_hand_case():
    """r² - σ_v² - var = [3, 1] (mean 2, sd sqrt(2)): floor = 2 + 2 sqrt(2)/sqrt(2) = 4; never negative."""
    resid = np.array([[2.0], [np.sqrt(2.0)]])
    var = np.array([[0.5], [0.5]])
    assert moment_floor(resid, var, np.array([0.5]))[0] == pytest.approx(4.0)
    assert moment_floor(np.zeros((5, 1)), np.ones((5, 1)), np.array([1.0]))[0] == 0.0


# --------------------------------------------------------------------------------------------------
# End-to-end accuracy on the 2D benchmark (D_a = 1000, D_pred = 100 as in the paper, smaller nets)


@pytest.fixture(scope="module")
def paper_splits(sys2d):
    data = simulate(sys2d, 1000 + 2000, seed=0)
    return split_for_task(data, 1000, 100, 2000, seed=0)


@pytest.fixture(scope="module")
def paper_models(sys2d, paper_splits):
    """GP and S-DKL on the paper's 2D data sizes (the paper's plain network 2-64-64-2, no linear part,
    shortened training): the over-confidence these tests reproduce is the paper's models'."""
    cfg = ModelConfig(hidden=(64, 64), epochs=150, gp_steps=150, gp_lr=0.1, linear_part=False)
    return {kind: train_model(dataclasses.replace(cfg, kind=kind), sys2d, *paper_splits, seed=0)
            for kind in ("gp", "s-dkl")}


@pytest.mark.parametrize("kind, max_err_mu, max_err_sigma", [("gp", 0.05, 0.05), ("s-dkl", 0.07, 0.06)])
def test_2d_accuracy_thresholds(sys2d, paper_models, kind, max_err_mu, max_err_sigma):
    m = paper_models[kind]
    rep = accuracy_report(m, sys2d, action=0, n_test=20_000, seed=1)
    raw = accuracy_report(m.uncalibrated(), sys2d, action=0, n_test=20_000, seed=1)
    assert rep["err_mu"] < max_err_mu
    assert rep["err_sigma"] < max_err_sigma
    assert rep["coverage_2sigma"] >= 0.90  # against the noise-free f
    assert rep["coverage_2sigma"] >= raw["coverage_2sigma"] - 1e-12
    assert m.calibrated_ok and np.all(m.calibration.holdout_coverage >= 0.93)
    assert np.all(m.calibration.holdout_coverage >= m.calibration.holdout_coverage_raw - 0.02)
    assert "err_mu" in format_accuracy_table({kind: {**rep, "raw": raw}})


def test_broken_model_fails_the_thresholds(sys2d, paper_models):
    """A model of the wrong action is far off: the accuracy check is not vacuous."""
    m = paper_models["gp"]
    wrong = dataclasses.replace(m, actions=(m.actions[1],) + m.actions[1:])
    rep = accuracy_report(wrong, sys2d, action=0, n_test=5_000, seed=1)
    assert rep["err_mu"] > 0.5 and rep["coverage_2sigma"] < 0.5


def test_calibration_raises_heldout_coverage(sys2d, paper_models):
    """S-DKL's raw posterior is over-confident; calibrated, coverage on fresh noisy data is ≥ 0.93."""
    m = paper_models["s-dkl"]
    fresh = simulate(sys2d, 3000, seed=99)
    raw_cov = []
    for a in range(4):
        x, y = fresh.for_action(a)
        mu, var = m.predict(x, a)
        assert np.all(np.mean(np.abs(y - mu) <= 2 * np.sqrt(var + sys2d.noise_var), axis=0) >= 0.93)
        mu, var = m.uncalibrated().predict(x, a)
        raw_cov.append(np.mean(np.abs(y - mu) <= 2 * np.sqrt(var + sys2d.noise_var), axis=0))
    assert np.min(raw_cov) < 0.93  # it was over-confident before
    # and it did have to widen: the additive floor (the default calibration) is positive somewhere
    assert max(dp.var_floor for ap in m.actions for dp in ap.dims) > 0
    assert m.calibrated_ok == m.calibration.calibrated_ok


def test_uncalibrated_model_flagged(sys2d, splits, paper_models):
    """With calibration off nothing is inflated and the flag reads the raw coverage; the paper-size S-DKL's
    raw coverage is below 0.93, so without calibration it would be flagged."""
    m = train_model(dataclasses.replace(FAST, calibrate=False), sys2d, *splits, seed=0)
    assert np.all(m.calibration.inflation == 1.0)
    assert np.array_equal(m.calibration.holdout_coverage, m.calibration.holdout_coverage_raw)
    assert m.calibrated_ok == bool(np.all(m.calibration.holdout_coverage_raw >= FAST.coverage_required))
    raw = paper_models["s-dkl"].uncalibrated()
    assert not raw.calibrated_ok and raw.calibration.holdout_coverage.min() < 0.93
    assert raw.calibration_summary().startswith("WARNING")
    with pytest.warns(CalibrationWarning, match="over-confident"):
        raw.warn_if_uncalibrated()
    assert not paper_models["s-dkl"].calibration_summary().startswith("WARNING")


def test_run_accuracy_variants_agree_with_accuracy_report(sys2d, paper_models):
    """The calibrated figures equal accuracy_report on the calibrated model (one shared prediction)."""
    # the test points and figures shared by accuracy_report and run_accuracy, private to learning/accuracy.py:
    # the test checks on purpose that both entries compute the same figures from one prediction
    from dkl2prism.learning.accuracy import _figures, _test_points

    m = paper_models["s-dkl"]
    x, f = _test_points(sys2d, 2, 3000, 4)
    mu, var = m.uncalibrated().predict(x, 2)
    direct = accuracy_report(m, sys2d, 2, 3000, 4)
    derived = _figures(m, 2, mu, var + m.calibration.var_floor[2][None, :], f)
    for key in ("err_mu", "err_sigma", "coverage_2sigma", "z_max"):
        assert derived[key] == pytest.approx(direct[key], rel=1e-9)


def test_stable_hyper_adds_noise_only_when_needed():
    from dkl2prism.learning.gp import stable_hyper

    z = np.array([[0.0], [0.0], [1.0]])  # a repeated point: K is singular without noise
    h = stable_hyper(z, GPHyper(1.0, 1.0, 0.0))
    assert h.noise > 0
    alpha, chol = posterior_arrays(z, np.array([1.0, 1.0, 0.0]), h)
    assert np.all(np.isfinite(alpha)) and np.all(np.isfinite(chol))
    assert stable_hyper(z, GPHyper(1.0, 1.0, 0.1)).noise == 0.1


# ---------------------------------------------------------------------------------------------------
# The small trained model shipped in models/
# ---------------------------------------------------------------------------------------------------


def test_shipped_sys2d_model_loads_and_predicts():
    task = load_task(ROOT / "specs" / "sys2d_phi2_pretrained.toml")
    m = load_model(ROOT / "models" / "sys2d_s-dkl")
    assert m.kind == "s-dkl" and m.action_names == task.system.action_names
    assert m.calibrated_ok
    x = np.random.default_rng(0).uniform(-2, 2, (2000, 2))
    for a in range(4):
        mu, var = m.predict(x, a)
        err = np.abs(mu - task.system.mean_step(x, a))
        assert err.max() < 0.2 and np.all(var > 0)
        assert np.mean(err <= 2 * np.sqrt(var)) > 0.9  # calibrated against the true f
