"""The learning stage: data -> LearnedModel (seven model kinds of the paper, calibrated).

Per action a (all actions trained together, see networks.py and gp.py):

1. network g_a (all kinds but ``gp``): ReLU MLP n -> hidden -> n predicting x+, trained on D_a
   (``-l`` kinds: on D_pred only), standardisation folded in, frozen. With model.networks =
   "per_output", g_a is n networks n -> hidden -> 1, one per output, joined block-diagonally.
2. one GP per output dimension j on D_pred, with kernel input and target by kind:

   | kind          | kernel input z(x) | GP target       | mean                     |
   |---------------|-------------------|-----------------|--------------------------|
   | gp            | x                 | x+_j            | GP                       |
   | nngp, nngp-l  | x                 | x+_j - g_a(x)_j | g_a(x)_j + GP (residual) |
   | f-dkl, f-dkl-l| g_a(x)            | x+_j            | GP                       |
   | s-dkl, s-dkl-l| g_a(x)_j          | x+_j            | GP                       |

   hyper-parameters by exact marginal likelihood, posterior arrays recomputed in float64.
3. calibration on the held-out set (calibration.py): var_scale = out_scale^2 * c_aj.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dkl2prism.config import MODEL_KINDS, NETWORK_LAYOUTS, ModelConfig
from dkl2prism.data import Dataset
from dkl2prism.errors import CalibrationWarning, ConfigError, DataError, RunDirError
from dkl2prism.learning.calibration import CalibrationRecord, calibrate_action, mean_standardised_square
from dkl2prism.learning.gp import GPHyper, group_by_size, posterior_arrays, stable_hyper, train_batch_gp
from dkl2prism.learning.networks import build_sequential, layer_sizes, train_networks, train_networks_per_output
from dkl2prism.learning.posterior import ActionPosterior, DimPosterior, network_forward
from dkl2prism.learning.threads import single_threaded
from dkl2prism.report import ProgressCallback
from dkl2prism.systems import System

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
ARRAYS = "posterior.npz"
PREDICT_CHUNK = 20_000  # rows per kernel evaluation: bounds memory to chunk x m float64s


def kernel_input_of(kind: str) -> str:
    if kind in ("gp", "nngp", "nngp-l"):
        return "state"
    return "net_all" if kind.startswith("f-dkl") else "net_j"


def uses_network(kind: str) -> bool:
    return kind != "gp"


def network_on_pred_only(kind: str) -> bool:
    return kind.endswith("-l")


@dataclass(frozen=True)
class LearnedModel:
    """The learned posterior of every action, its calibration, and how long training took."""

    kind: str
    action_names: tuple[str, ...]
    actions: tuple[ActionPosterior, ...]
    noise_var: np.ndarray  # (n,) the system's process-noise variances
    calibration: CalibrationRecord
    train_s: float
    network_mse: np.ndarray | None = None  # (A, n) network training MSE (None for ``gp``)

    @property
    def dim(self) -> int:
        return int(self.noise_var.shape[0])

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def calibrated_ok(self) -> bool:
        """Held-out (cross-fitted) 2σ coverage ≥ coverage_required in every (action, dim)."""
        return self.calibration.calibrated_ok

    def calibration_summary(self) -> str:
        """One line for the run summary; when coverage is short it names the worst (action, dim)."""
        cal = self.calibration
        cov = cal.holdout_coverage
        a, j = np.unravel_index(int(np.argmin(cov)), cov.shape)
        if cal.calibrated and cal.var_floor is not None:
            how = f"additive variance floor, max {float(np.max(cal.var_floor)):.3g}"
        else:
            how = "no calibration (model.calibrate = false)"
        line = (f"held-out 2σ coverage min {cov.min():.3f} (action {self.action_names[a]}, dim {j}; raw "
                f"{cal.holdout_coverage_raw.min():.3f}; {how})")
        if cal.holdout_msr is not None:
            line += f"; held-out mean squared z max {cal.holdout_msr.max():.2f} (1 when honest)"
        if self.calibrated_ok:
            return line
        return (f"WARNING: the learned model is over-confident: {line} is below the required "
                f"{cal.coverage_required:.3f}; its guarantees may not hold for the true system. Set "
                "model.calibrate = true, give more data, or train the network longer.")

    def warn_if_uncalibrated(self) -> None:
        """Issue a CalibrationWarning when held-out coverage is below the required level."""
        if not self.calibrated_ok:
            warnings.warn(self.calibration_summary(), CalibrationWarning, stacklevel=2)

    def predict(self, x: np.ndarray, action: int) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and latent variance of f(x, action), each (N, n) float64."""
        if not 0 <= int(action) < self.n_actions:
            raise ConfigError(
                f"action index {action} out of range 0..{self.n_actions - 1} ({list(self.action_names)})"
            )
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise DataError(f"states must have shape (N, {self.dim}), got {x.shape}")
        post = self.actions[int(action)]
        if x.shape[0] <= PREDICT_CHUNK:
            return post.predict(x)
        parts = [post.predict(x[i : i + PREDICT_CHUNK]) for i in range(0, x.shape[0], PREDICT_CHUNK)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def uncalibrated(self) -> LearnedModel:
        """The same model with the calibration removed (var_scale = out_scale^2, no floor): the raw posterior."""
        actions = tuple(
            ActionPosterior(
                network=ap.network,
                dims=tuple(dataclasses.replace(dp, var_scale=dp.out_scale**2, var_floor=0.0) for dp in ap.dims),
            )
            for ap in self.actions
        )
        cal = dataclasses.replace(
            self.calibration,
            inflation=np.ones_like(self.calibration.inflation),
            holdout_coverage=self.calibration.holdout_coverage_raw,
            calibrated=False,
        )
        return dataclasses.replace(self, actions=actions, calibration=cal)

    def save(self, directory: str | Path) -> Path:
        """Write manifest.json, posterior.npz and net_<a>.pt into ``directory`` (atomically replaced)."""
        return _save(self, Path(directory))


# ---------------------------------------------------------------------------------------------------
# Training


def _check_inputs(model_cfg: ModelConfig, system: System, d_a: Dataset, d_pred: Dataset,
                  d_hold: Dataset) -> None:
    if model_cfg.kind not in MODEL_KINDS:
        raise ConfigError(f"model.kind '{model_cfg.kind}' is not one of {', '.join(MODEL_KINDS)}")
    if uses_network(model_cfg.kind):
        if model_cfg.epochs <= 0 or model_cfg.batch_size <= 0 or not model_cfg.lr > 0:
            raise ConfigError("model.epochs, model.batch_size and model.lr must be positive")
        if not model_cfg.hidden or any(h <= 0 for h in model_cfg.hidden):
            raise ConfigError(
                f"model.hidden must be a non-empty list of positive layer widths, got {model_cfg.hidden}"
            )
    if model_cfg.networks not in NETWORK_LAYOUTS:
        raise ConfigError(f"model.networks must be one of {', '.join(repr(v) for v in NETWORK_LAYOUTS)}, "
                          f"got {model_cfg.networks!r}")
    if model_cfg.gp_steps < 0 or not model_cfg.gp_lr > 0:
        raise ConfigError("model.gp_steps must be ≥ 0 and model.gp_lr positive")
    if not 0 < model_cfg.coverage_required <= 1:
        raise ConfigError(f"model.coverage_required must be in (0, 1], got {model_cfg.coverage_required}")
    for name, d in (("D_a", d_a), ("D_pred", d_pred), ("held-out set", d_hold)):
        if d.x.shape[0] and d.dim != system.dim:
            raise DataError(f"{name} has {d.dim} state columns, the system has dimension {system.dim}")
    for a, name in enumerate(system.action_names):
        n_pred = int(np.sum(d_pred.u == a))
        if n_pred < 2:
            raise DataError(f"action {name} (id {a}) has {n_pred} points in D_pred; the GP needs at least 2")
        if uses_network(model_cfg.kind) and int(np.sum(d_a.u == a)) < 2:
            raise DataError(f"action {name} (id {a}) has fewer than 2 points in D_a to train its network")
        if int(np.sum(d_hold.u == a)) < 10:
            raise DataError(
                f"action {name} (id {a}) has {int(np.sum(d_hold.u == a))} held-out points; calibration "
                "and the coverage check need at least 10 (raise data.n_holdout or give more data)"
            )


def train_model(model_cfg: ModelConfig, system: System, d_a: Dataset, d_pred: Dataset, d_hold: Dataset,
                seed: int, progress: ProgressCallback | None = None) -> LearnedModel:
    """Train the model of kind ``model_cfg.kind`` for every action of ``system`` (module docstring)."""
    _check_inputs(model_cfg, system, d_a, d_pred, d_hold)
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    kind = model_cfg.kind
    n, n_act = system.dim, system.n_actions
    nv = np.asarray(system.noise_var, dtype=np.float64)
    pred = [d_pred.for_action(a) for a in range(n_act)]

    nets: list[nn.Sequential | None] = [None] * n_act
    mse = None
    if uses_network(kind):
        src = d_pred if network_on_pred_only(kind) else d_a
        data = [src.for_action(a) for a in range(n_act)]
        per_output = model_cfg.networks == "per_output"
        shape = f"{n}-{'-'.join(map(str, model_cfg.hidden))}-{1 if per_output else n}"
        say(f"{kind}: pretraining {n_act * n if per_output else n_act} networks {shape}"
            f"{' (one per action and output)' if per_output else ''}"
            f"{' plus a linear part' if model_cfg.linear_part else ''} "
            f"on {'D_pred' if network_on_pred_only(kind) else 'D_a'} ({sum(len(d[0]) for d in data)} points)")
        epochs = model_cfg.epochs
        if network_on_pred_only(kind):
            # The same number of optimiser steps as the full kind: an "-L" network sees fewer points,
            # not less training (otherwise it would be under-trained, not data-limited).
            bs = model_cfg.batch_size
            steps_full = -(-min(len(d_a.for_action(a)[0]) for a in range(n_act)) // bs)
            steps_l = -(-min(len(d[0]) for d in data) // bs)
            epochs = max(1, epochs * steps_full // max(1, steps_l))
        trainer = train_networks_per_output if per_output else train_networks
        trained, mse = trainer([d[0] for d in data], [d[1] for d in data], model_cfg.hidden,
                               epochs, model_cfg.batch_size, model_cfg.lr, seed, progress, model_cfg.linear_part,
                               model_cfg.val_fraction, model_cfg.patience)
        nets = list(trained)

    # GP inputs and standardised targets for every (action, dim) pair, flattened as index a * n + j.
    kin = kernel_input_of(kind)
    mean_net = kind in ("nngp", "nngp-l")
    z_all, t_all, shift, scale = [], [], np.zeros(n_act * n), np.ones(n_act * n)
    for a in range(n_act):
        x, y = pred[a]
        g = network_forward(nets[a], x) if nets[a] is not None else None
        for j in range(n):
            if kin == "state":
                z = x
            else:
                assert g is not None
                z = g if kin == "net_all" else g[:, j : j + 1]
            target = y[:, j] - g[:, j] if mean_net and g is not None else y[:, j]
            i = a * n + j
            shift[i] = target.mean()
            sd = target.std()
            scale[i] = sd if sd > 1e-12 else 1.0
            z_all.append(np.ascontiguousarray(z, dtype=np.float64))
            t_all.append((target - shift[i]) / scale[i])
    noise_init = np.tile(nv, n_act) / scale**2
    say(f"{kind}: fitting {n_act * n} GP hyper-parameter sets ({model_cfg.gp_steps} Adam steps)")
    hypers: list[GPHyper] = [GPHyper(1.0, 1.0, 1.0)] * (n_act * n)  # placeholders, all overwritten
    for _m, idx in group_by_size([len(t) for t in t_all]).items():
        torch.manual_seed(seed)
        hs = train_batch_gp(np.stack([z_all[i] for i in idx]), np.stack([t_all[i] for i in idx]),
                            noise_init[idx], model_cfg.gp_steps, model_cfg.gp_lr)
        with single_threaded():  # scipy's Cholesky factors, one per GP: see threads.py
            for i, h in zip(idx, hs):
                hypers[i] = stable_hyper(z_all[i], h)

    actions_raw = []
    for a in range(n_act):
        dims = []
        for j in range(n):
            i = a * n + j
            with single_threaded():  # see threads.py
                alpha, chol = posterior_arrays(z_all[i], t_all[i], hypers[i])
            dims.append(DimPosterior(
                kernel_input=kin, dim=j, z_train=z_all[i], alpha=alpha, chol=chol,
                lengthscale=hypers[i].lengthscale, outputscale=hypers[i].outputscale, noise=hypers[i].noise,
                out_shift=float(shift[i]), out_scale=float(scale[i]), var_scale=float(scale[i] ** 2),
                mean_net=mean_net,
            ))
        actions_raw.append(ActionPosterior(network=nets[a], dims=tuple(dims)))

    # Calibration on the held-out set.
    rng = np.random.default_rng(seed + 104_729)
    cov_raw = np.zeros((n_act, n))
    cov_cal = np.zeros((n_act, n))
    floor = np.zeros((n_act, n))
    applied = np.zeros((n_act, n))  # the floor actually added to the variance
    cov_floor = np.zeros((n_act, n))
    msr = np.zeros((n_act, n))
    n_hold = np.zeros(n_act, dtype=np.int64)
    for a in range(n_act):
        xh, yh = d_hold.for_action(a)
        with single_threaded():  # see threads.py
            mu, var = actions_raw[a].predict(xh)
        cal = calibrate_action(yh - mu, var, nv, rng)
        n_hold[a] = len(xh)
        cov_raw[a] = cal.coverage_raw
        floor[a], cov_floor[a] = cal.var_floor, cal.coverage_floor
        if model_cfg.calibrate:
            # The additive floor (calibration.py): honest where the held-out 2σ test on noisy targets
            # cannot see errors below the noise, and tighter than inflation (measured in BENCHMARKS.md).
            applied[a] = cal.var_floor
            cov_cal[a] = cal.coverage_floor
            msr[a] = mean_standardised_square(yh - mu, var + cal.var_floor[None, :], nv)
        else:
            cov_cal[a] = cal.coverage_raw
            msr[a] = mean_standardised_square(yh - mu, var, nv)
    actions = tuple(
        ActionPosterior(network=ap.network, dims=tuple(
            dataclasses.replace(dp, var_scale=dp.out_scale**2, var_floor=float(applied[a, dp.dim])) for dp in ap.dims
        ))
        for a, ap in enumerate(actions_raw)
    )
    # inflation: all ones, no multiplicative factor is applied (calibration.py's docstring)
    record = CalibrationRecord(inflation=np.ones((n_act, n)), holdout_coverage_raw=cov_raw, holdout_coverage=cov_cal,
                               n_holdout=n_hold, coverage_required=model_cfg.coverage_required,
                               calibrated=model_cfg.calibrate, var_floor=floor,
                               holdout_coverage_floor=cov_floor, holdout_msr=msr)
    train_s = time.perf_counter() - t0
    say(f"{kind}: trained in {train_s:.1f} s; held-out 2σ coverage min {cov_cal.min():.3f} "
        f"(raw {cov_raw.min():.3f}), variance floor max {applied.max():.3g}")
    return LearnedModel(kind=kind, action_names=tuple(system.action_names), actions=actions, noise_var=nv,
                        calibration=record, train_s=train_s, network_mse=mse)


# ---------------------------------------------------------------------------------------------------
# Save / load


def _save(model: LearnedModel, directory: Path) -> Path:
    directory = directory.resolve()
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        arrays: dict[str, np.ndarray] = {}
        actions_meta = []
        for a, ap in enumerate(model.actions):
            dims_meta = []
            for dp in ap.dims:
                key = f"a{a}_d{dp.dim}"
                arrays[f"{key}_z"] = dp.z_train
                arrays[f"{key}_alpha"] = dp.alpha
                arrays[f"{key}_chol"] = dp.chol
                dims_meta.append({
                    "dim": dp.dim, "kernel_input": dp.kernel_input, "lengthscale": dp.lengthscale,
                    "outputscale": dp.outputscale, "noise": dp.noise, "out_shift": dp.out_shift,
                    "out_scale": dp.out_scale, "var_scale": dp.var_scale, "mean_net": dp.mean_net,
                    "var_floor": dp.var_floor,
                })
            net_meta: dict[str, object] | None = None
            if ap.network is not None:
                net_file = f"net_{a}.pt"
                net_meta = {"file": net_file, "sizes": layer_sizes(ap.network)}
                torch.save(ap.network.state_dict(), tmp / net_file)
            actions_meta.append({"network": net_meta, "dims": dims_meta})
        np.savez(tmp / ARRAYS, **arrays)  # type: ignore[arg-type]
        manifest = {
            "format": "dkl2prism-learned-model",
            "version": FORMAT_VERSION,
            "kind": model.kind,
            "action_names": list(model.action_names),
            "noise_var": model.noise_var.tolist(),
            "train_s": model.train_s,
            "network_mse": None if model.network_mse is None else model.network_mse.tolist(),
            "calibration": model.calibration.to_json(),
            "actions": actions_meta,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
        if directory.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old-", dir=directory.parent))
            os.rmdir(old)
            os.rename(directory, old)
            os.rename(tmp, directory)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def load_model(directory: str | Path) -> LearnedModel:
    """Read a model written by ``LearnedModel.save``; predictions are identical to the saved model's."""
    d = Path(directory)
    if not d.is_dir():
        raise RunDirError(f"model directory {d} does not exist (train a model first, or check the path)")
    mpath = d / MANIFEST
    if not mpath.is_file():
        raise RunDirError(f"{d} is not a saved dkl2prism model: {MANIFEST} is missing")
    try:
        man = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunDirError(f"{mpath} is corrupt ({e}); delete {d} and train again") from None
    if not isinstance(man, dict) or man.get("format") != "dkl2prism-learned-model":
        raise RunDirError(f"{mpath} is not a dkl2prism learned-model manifest")
    if man.get("version") != FORMAT_VERSION:
        raise RunDirError(
            f"{d} was written in model format version {man.get('version')}, this dkl2prism reads version "
            f"{FORMAT_VERSION}; train the model again"
        )
    try:
        with np.load(d / ARRAYS, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=np.float64) for k in z.files}
        actions = []
        for a, am in enumerate(man["actions"]):
            net = None
            if am["network"] is not None:
                net = build_sequential(am["network"]["sizes"])
                state = torch.load(d / am["network"]["file"], weights_only=True)
                net.load_state_dict(state)
                for p in net.parameters():
                    p.requires_grad_(False)
            dims = []
            for dm in am["dims"]:
                key = f"a{a}_d{dm['dim']}"
                dims.append(DimPosterior(
                    kernel_input=dm["kernel_input"], dim=int(dm["dim"]), z_train=arrays[f"{key}_z"],
                    alpha=arrays[f"{key}_alpha"], chol=arrays[f"{key}_chol"],
                    lengthscale=float(dm["lengthscale"]), outputscale=float(dm["outputscale"]),
                    noise=float(dm["noise"]), out_shift=float(dm["out_shift"]),
                    out_scale=float(dm["out_scale"]), var_scale=float(dm["var_scale"]),
                    mean_net=bool(dm["mean_net"]), var_floor=float(dm.get("var_floor", 0.0)),
                ))
            actions.append(ActionPosterior(network=net, dims=tuple(dims)))
        mse = man.get("network_mse")
        return LearnedModel(
            kind=str(man["kind"]),
            action_names=tuple(man["action_names"]),
            actions=tuple(actions),
            noise_var=np.asarray(man["noise_var"], dtype=np.float64),
            calibration=CalibrationRecord.from_json(man["calibration"]),
            train_s=float(man["train_s"]),
            network_mse=None if mse is None else np.asarray(mse, dtype=np.float64),
        )
    except RunDirError:
        raise
    except Exception as e:  # noqa: BLE001 - any missing file, key or shape mismatch means a corrupt dir
        raise RunDirError(f"saved model in {d} is incomplete or corrupt ({type(e).__name__}: {e}); "
                          "delete it and train again") from None
