"""model.networks = "per_output": one network per action and output, joined block-diagonally.

The joined network must compute what the separate networks compute (to BLAS's rounding: the order of
summation differs), and CROWN on it must give each output the bound CROWN gives that output's own network
(a backward pass from output j never leaves block j). Both are checked, plus a hand case, soundness by
sampling and the learning stage end to end.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from dkl2prism.bounds.crown import relax_network, relax_network_split
from dkl2prism.config import ModelConfig, task_from_dict
from dkl2prism.data import simulate, split_for_task
from dkl2prism.errors import ConfigError
from dkl2prism.learning import load_model, train_model
from dkl2prism.learning.networks import (
    block_diagonal,
    build_sequential,
    train_networks,
    train_networks_per_output,
    with_linear_part,
)
from dkl2prism.summary import network_record
from dkl2prism.systems import load_system
from tests.paths import ROOT


def _random_net(sizes: list[int], seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return build_sequential(sizes)  # PyTorch's default initialisation: random weights


@pytest.fixture(scope="module")
def parts() -> list[nn.Sequential]:
    return [_random_net([3, 8, 6, 1], seed) for seed in range(4)]


def test_block_diagonal_hand_case():
    # Two networks 1 -> 1 -> 1: relu(2x + 1) * 3 - 1 and relu(-x) * 5 + 2.
    def net(w1, b1, w2, b2):
        n = _random_net([1, 1, 1], 0)
        n[0].weight.fill_(w1), n[0].bias.fill_(b1), n[2].weight.fill_(w2), n[2].bias.fill_(b2)
        return n

    joined = block_diagonal([net(2.0, 1.0, 3.0, -1.0), net(-1.0, 0.0, 5.0, 2.0)])
    assert joined[0].weight.tolist() == [[2.0], [-1.0]] and joined[0].bias.tolist() == [1.0, 0.0]
    assert joined[2].weight.tolist() == [[3.0, 0.0], [0.0, 5.0]] and joined[2].bias.tolist() == [-1.0, 2.0]
    out = joined(torch.tensor([[-2.0], [1.0]], dtype=torch.float64))
    assert out.tolist() == [[-1.0, 12.0], [8.0, 2.0]]


def test_block_diagonal_forward_is_the_separate_networks(parts):
    joined = block_diagonal(parts)
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(500, 3)))
    with torch.no_grad():
        sep = torch.cat([p(x) for p in parts], dim=1)
        assert torch.allclose(joined(x), sep, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("pieces", [(1, 1, 1), (2, 1, 3)])
def test_crown_on_the_joined_network_equals_crown_per_network(parts, pieces):
    rng = np.random.default_rng(1)
    lo = rng.uniform(-2, 1, size=(40, 3))
    hi = lo + rng.uniform(0.05, 1.5, size=(40, 3))
    joined = relax_network_split(block_diagonal(parts), lo, hi, pieces)
    for j, p in enumerate(parts):
        own = relax_network_split(p, lo, hi, pieces)
        tol = 1e-9 * (1 + np.abs(own.out_lo[:, 0]) + np.abs(own.out_hi[:, 0]))
        assert np.all(np.abs(joined.out_lo[:, j] - own.out_lo[:, 0]) <= tol)
        assert np.all(np.abs(joined.out_hi[:, j] - own.out_hi[:, 0]) <= tol)
        assert np.allclose(joined.A_lo[:, j], own.A_lo[:, 0], rtol=0, atol=1e-9)
        assert np.allclose(joined.A_hi[:, j], own.A_hi[:, 0], rtol=0, atol=1e-9)
    # and the joined bounds hold at many points of every box
    x = lo[:, None] + (hi - lo)[:, None] * rng.uniform(size=(40, 2000, 3))
    with torch.no_grad():
        g = block_diagonal(parts)(torch.from_numpy(x)).numpy()
    assert np.all(g >= joined.out_lo[:, None]) and np.all(g <= joined.out_hi[:, None])
    lin_lo = np.einsum("boi,bpi->bpo", joined.A_lo, x) + joined.b_lo[:, None]
    lin_hi = np.einsum("boi,bpi->bpo", joined.A_hi, x) + joined.b_hi[:, None]
    assert np.all(lin_lo <= g + 1e-9) and np.all(g <= lin_hi + 1e-9)


def test_block_diagonal_refuses_mismatched_networks():
    with pytest.raises(ValueError, match="equal layer sizes"):
        block_diagonal([_random_net([3, 4, 1], 0), _random_net([3, 5, 1], 1)])
    with pytest.raises(ValueError, match="one output"):
        block_diagonal([_random_net([3, 4, 2], 0)])


def test_per_output_training_fits_and_is_block_diagonal():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(800, 2))
    y = np.stack([np.sin(2 * x[:, 0]), x[:, 0] * x[:, 1]], axis=1)
    nets, mse = train_networks_per_output([x, x], [y, -y], (16,), epochs=60, batch_size=50, lr=3e-3, seed=0)
    assert len(nets) == 2 and mse.shape == (2, 2) and np.all(mse < 0.02)
    w2 = nets[0][2].weight
    assert w2.shape == (2, 32) and torch.all(w2[0, 16:] == 0) and torch.all(w2[1, :16] == 0)


def test_learning_stage_with_per_output_networks(tmp_path):
    sys2d = load_system(ROOT / "models" / "sys2d.py")
    d_a, d_pred, d_hold = split_for_task(simulate(sys2d, 1000, seed=3), 600, 60, 400, seed=3)
    cfg = ModelConfig(kind="s-dkl", hidden=(16, 16), epochs=30, gp_steps=40, networks="per_output",
                      linear_part=False)
    m = train_model(cfg, sys2d, d_a, d_pred, d_hold, seed=0)
    net = m.actions[0].network
    assert [lin.out_features for lin in net if isinstance(lin, nn.Linear)] == [32, 32, 2]
    x = np.random.default_rng(1).uniform(-2, 2, size=(50, 2))
    back = load_model(m.save(tmp_path / "model"))
    for a in range(sys2d.n_actions):
        mu, var = m.predict(x, a)
        mu2, var2 = back.predict(x, a)
        assert np.array_equal(mu, mu2) and np.array_equal(var, var2)
    cfg_lp = dataclasses.replace(cfg, linear_part=True)
    m_lp = train_model(cfg_lp, sys2d, d_a, d_pred, d_hold, seed=0)
    assert [lin.out_features for lin in m_lp.actions[0].network if isinstance(lin, nn.Linear)] == [34, 34, 2]
    assert np.all(m_lp.network_mse < 0.05)  # 600 points, 30 epochs: a sanity bound, not accuracy
    # the run summary records how the network was built and its stored sizes
    raw = {"name": "t", "system": "sys2d", "formula": "F(a)", "regions": {"a": [[[1.0, 2.0], [1.0, 2.0]]]},
           "model": {"networks": "per_output", "linear_part": True, "hidden": [16, 16]}}
    rec = network_record(task_from_dict(raw, ROOT / "specs" / "t.toml"), m_lp)
    assert rec == {"sizes": [2, 34, 34, 2], "layout": "per_output", "linear_part": True, "hidden": [16, 16]}
    with pytest.raises(ConfigError, match="model.networks must be one of"):
        train_model(dataclasses.replace(cfg, networks="separate"), sys2d, d_a, d_pred, d_hold, seed=0)


def test_task_file_reads_networks():
    raw = {"name": "t", "system": "sys2d", "formula": "F(a)", "regions": {"a": [[[1.0, 2.0], [1.0, 2.0]]]},
           "model": {"networks": "per_output", "linear_part": True}}
    task = task_from_dict(raw, ROOT / "specs" / "t.toml")
    assert task.model.networks == "per_output" and task.model.linear_part is True
    assert relax_network  # imported for the reader: the joined network goes through the same CROWN


# --------------------------------------------------------------------------------------------------
# model.linear_part: x -> C x + d + mlp(x) as one Sequential with pass-through neurons


def test_linear_part_hand_case():
    # mlp(x) = relu(x) (1 -> 1 -> 1), C = 2, d = -1; data box [0, 1]: w = 1 + 0 + 1 + 1 = 3, D = [-3, 4],
    # K = 1 - min_D(2x - 1) = 1 - (-7) = 8.
    mlp = _random_net([1, 1, 1], 0)
    mlp[0].weight.fill_(1.0), mlp[0].bias.fill_(0.0), mlp[2].weight.fill_(1.0), mlp[2].bias.fill_(0.0)
    net = with_linear_part(mlp, np.array([[2.0]]), np.array([-1.0]), np.array([0.0]), np.array([1.0]))
    assert net[0].weight.tolist() == [[1.0], [2.0]] and net[0].bias.tolist() == [0.0, 7.0]
    assert net[2].weight.tolist() == [[1.0, 1.0]] and net[2].bias.tolist() == [-8.0]
    x = torch.tensor([[-3.0], [-0.5], [0.0], [0.7], [4.0]], dtype=torch.float64)
    assert np.allclose(net(x)[:, 0].numpy(), [-7.0, -2.0, -1.0, 2 * 0.7 - 1 + 0.7, 11.0], rtol=0, atol=1e-14)
    # on a box inside D, CROWN is exact for this network: 3x - 1 on [0, 1] (relu active), 2x - 1 on [-1, 0]
    r = relax_network(net, np.array([[0.0], [-1.0]]), np.array([[1.0], [0.0]]))
    assert np.allclose(r.out_lo[:, 0], [-1.0, -3.0]) and np.allclose(r.out_hi[:, 0], [2.0, -1.0])


def test_linear_part_network_equals_linear_plus_mlp_and_crown_is_sound():
    rng = np.random.default_rng(4)
    mlp = _random_net([3, 10, 7, 2], 5)
    C, d = rng.normal(size=(2, 3)) * 3, rng.normal(size=2)
    lo, hi = np.array([-1.0, 0.0, 2.0]), np.array([1.0, 4.0, 3.0])
    net = with_linear_part(mlp, C, d, lo, hi)
    x = lo + (hi - lo) * rng.uniform(-1.0, 2.0, size=(3000, 3))  # inside D (the data box ± more than its width)
    with torch.no_grad():
        want = mlp(torch.from_numpy(x)).numpy() + x @ C.T + d
        assert np.allclose(net(torch.from_numpy(x)).numpy(), want, rtol=1e-12, atol=1e-12)
    blo = lo + (hi - lo) * rng.uniform(-1.0, 1.5, size=(60, 3))
    bhi = np.minimum(blo + rng.uniform(0.05, 1.0, size=(60, 3)) * (hi - lo), hi + (hi - lo))
    joint = relax_network_split(net, blo, bhi, (1, 1, 1))
    alone = relax_network_split(mlp, blo, bhi, (1, 1, 1))
    lin_w = np.abs(C) @ (bhi - blo).T  # width of C x over each box, (2, 60)
    # (up to the rounding margin relax_network adds, which grows with the pass-through's offset K)
    margin = 1e-7 * (1.0 + np.abs(joint.out_lo) + np.abs(joint.out_hi))
    assert np.all(joint.out_hi - joint.out_lo <= alone.out_hi - alone.out_lo + lin_w.T + margin)
    xs = blo[:, None] + (bhi - blo)[:, None] * rng.uniform(size=(60, 1500, 3))
    with torch.no_grad():
        g = net(torch.from_numpy(xs)).numpy()
    assert np.all(g >= joint.out_lo[:, None]) and np.all(g <= joint.out_hi[:, None])


def test_linear_part_training_recovers_a_linear_map():
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, size=(1000, 2))
    y = np.stack([3 * x[:, 0] - 2 * x[:, 1] + 1, 0.5 * x[:, 1] + 0.1 * np.sin(3 * x[:, 0])], axis=1)
    for trainer in (train_networks_per_output, train_networks):
        nets, mse = trainer([x], [y], (16,), 40, 50, 3e-3, 0, None, True)
        # output 0 is linear: the fit alone recovers it; output 1 beats the linear fit's own residual
        # (variance of 0.1 sin(3 x1) ≈ 0.005)
        assert mse[0, 0] < 1e-3 and mse[0, 1] < 0.004, (trainer.__name__, mse)
    with pytest.raises(ValueError, match="with_linear_part"):
        with_linear_part(_random_net([3, 4, 1], 0), np.ones((2, 3)), np.zeros(2), np.zeros(3), np.ones(3))


# --------------------------------------------------------------------------------------------------
# Early stopping (model.val_fraction, model.patience)


def _noisy_sine(seed: int, n: int = 600):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(n, 1))
    return x, np.sin(3 * x) + 0.3 * rng.normal(size=(n, 1))


def test_early_stopping_stops_keeps_best_weights_and_is_deterministic():
    xs, ys = zip(*(_noisy_sine(s) for s in (0, 1)))
    msgs: list[str] = []
    nets, mse = train_networks(list(xs), list(ys), (64, 64), epochs=400, batch_size=32, lr=3e-3, seed=0,
                               progress=lambda m, *_: msgs.append(m), val_fraction=0.2, patience=5)
    stop = [m for m in msgs if "annealing the step size over 5 more" in m]
    assert len(stop) == 1
    last = int(msgs[-1].split("epoch ")[1].split("/")[0])  # stopping epoch + the 5 annealing epochs
    assert last == int(stop[0].split("after epoch ")[1].split("/")[0]) + 5 < 400
    # the kept weights are each network's best on its validation points: no later epoch beats them there
    again, mse2 = train_networks(list(xs), list(ys), (64, 64), epochs=400, batch_size=32, lr=3e-3, seed=0,
                                 val_fraction=0.2, patience=5)
    x = np.linspace(-1, 1, 50)[:, None]
    for a, b in zip(nets, again):
        assert torch.equal(a(torch.as_tensor(x)), b(torch.as_tensor(x)))
    assert np.array_equal(mse, mse2) and mse.shape == (2, 1)
    # close to the noise-free sine (noise variance 0.09): stopping did not leave it under-trained
    for net in nets:
        err = net(torch.as_tensor(x)).detach().numpy() - np.sin(3 * x)
        assert np.sqrt(np.mean(err**2)) < 0.1


def test_best_epoch_weights_are_restored():
    """With patience 1 training anneals right after the first epoch that does not improve, for one epoch;
    the weights returned must be those of the best epoch, i.e. their validation loss is the best reported."""
    from dkl2prism.learning.networks import _validation_split

    x, y = _noisy_sine(2, 400)
    msgs: list[str] = []
    nets, _ = train_networks([x], [y], (32,), epochs=200, batch_size=16, lr=1e-2, seed=3,
                             progress=lambda m, *_: msgs.append(m), val_fraction=0.25, patience=1)
    best = float([m for m in msgs if "validation" in m][-1].split("validation ")[1].split(" ")[0])
    _, val_idx = _validation_split([400], 0.25, 3)
    xv, yv = x[val_idx[0]], y[val_idx[0]]
    # validation MSE in standardised units, as training reports it (targets scaled by their std on all points)
    pred = nets[0](torch.as_tensor(xv)).detach().numpy()
    assert np.mean((pred - yv) ** 2) / y.std() ** 2 == pytest.approx(best, rel=1e-2)


def test_validation_split_is_seeded_and_disjoint():
    from dkl2prism.learning.networks import _validation_split

    tr, va = _validation_split([100, 37], 0.1, seed=4)
    tr2, va2 = _validation_split([100, 37], 0.1, seed=4)
    assert all(np.array_equal(a, b) for a, b in zip(tr + va, tr2 + va2))
    assert [len(v) for v in va] == [10, 3] and [len(t) for t in tr] == [90, 34]
    assert all(set(t).isdisjoint(v) and len(set(t) | set(v)) == n for t, v, n in zip(tr, va, [100, 37]))
    assert _validation_split([100, 5], 0.1, seed=4) == (None, [])  # 5 points: no validation point
    assert _validation_split([100], 0.0, seed=4) == (None, [])


def test_no_early_stopping_is_the_full_schedule():
    """val_fraction = 0 trains on all points for all epochs (the behaviour before early stopping)."""
    x, y = _noisy_sine(5, 200)
    msgs: list[str] = []
    train_networks([x], [y], (8,), epochs=12, batch_size=50, lr=1e-2, seed=0,
                   progress=lambda m, *_: msgs.append(m), val_fraction=0.0)
    assert not any("annealing" in m or "validation" in m for m in msgs) and "epoch 12/12" in msgs[-1]


@pytest.mark.parametrize(("field", "value", "message"), [
    ("val_fraction", 1.0, r"model.val_fraction .* must be in \[0, 1\), got 1.0"),
    ("val_fraction", -0.1, r"model.val_fraction .* must be in \[0, 1\)"),
    ("patience", 0, r"model.patience .* must be at least 1, got 0"),
])
def test_early_stopping_settings_are_checked(field, value, message):
    with pytest.raises(ConfigError, match=message):
        ModelConfig(**{field: value})
    raw = {"name": "t", "system": "sys2d", "formula": "F(a)", "regions": {"a": [[[1.0, 2.0], [1.0, 2.0]]]},
           "model": {field: value}}
    with pytest.raises(ConfigError, match=message):
        task_from_dict(raw, ROOT / "specs" / "t.toml")
