"""q-VAE's encoder, latent dynamics and decoder, its training with one optimizer variant, and the
four prediction errors on held-out trajectories."""

from __future__ import annotations

import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any

import pandas as pd
import torch
from torch import nn
from tqdm.auto import tqdm

from sb3_damsgrad.experiments.common.networks import make_network
from sb3_damsgrad.experiments.common.seeds import stream_seeds
from sb3_damsgrad.experiments.common.variants import Variant
from sb3_damsgrad.experiments.latent.data import DataConfig, make_dataset
from sb3_damsgrad.optim.damsgrad import validate_learning

__all__ = ["METRICS", "Config", "LatentDynamics", "evaluate", "run_all", "train", "windows"]

#: the reported prediction errors, as (column, title)
METRICS = (
    ("state_1step", "state, 1-step"),
    ("state_Tstep", "state, T-step"),
    ("latent_1step", "latent, 1-step"),
    ("latent_Tstep", "latent, T-step"),
)


@dataclass(frozen=True)
class Config:
    """The model and its training schedule.

    :param data: the data set
    :param updates: optimizer updates per run
    :param lr: learning rate (the paper's 3e-4)
    :param betas: ``(beta1, beta2)`` of every variant
    :param batch_size: transitions per update, drawn from the training trajectories
    :param latent_dim: dimension of the latent ``z``
    :param hidden: units per hidden layer of each network
    :param layers: hidden layers of each network
    :param kl_weight: ``beta`` of the KL term
    :param latent_weight: ``gamma`` of the bootstrapped latent-dynamics term
    :param log_every: updates per logged window of training loss and replacement rate
    :param eval_every: updates between evaluations on the held-out trajectories, a multiple of ``log_every``
    :param horizon: ``T`` of the T-step errors: states predicted from the first of each window
    """

    data: DataConfig = field(default_factory=DataConfig)
    updates: int = 10_000
    lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 64
    latent_dim: int = 12
    hidden: int = 100
    layers: int = 5
    kl_weight: float = 0.01
    latent_weight: float = 0.01
    log_every: int = 100
    eval_every: int = 1000
    horizon: int = 10

    def __post_init__(self) -> None:
        if not 1 <= self.horizon < self.data.length:
            raise ValueError(f"horizon={self.horizon} must be in [1, length - 1 = {self.data.length - 1}]")
        for name in ("updates", "batch_size", "latent_dim", "hidden", "layers", "log_every", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        for name in ("kl_weight", "latent_weight"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ValueError(f"{name}={getattr(self, name)} must be finite and >= 0")
        validate_learning(self.lr, self.betas)
        # train() evaluates only where a logged window ends: any other eval_every would be skipped there
        if self.eval_every % self.log_every != 0:
            raise ValueError(f"eval_every={self.eval_every} must be a multiple of log_every={self.log_every}")


class LatentDynamics(nn.Module):
    """Encoder, latent dynamics and decoder in series (q-VAE's structure), each the paper's MLP.

    :param state_dim: dimension of a state
    :param latent_dim: dimension of the latent
    :param hidden: units per hidden layer
    :param layers: hidden layers per network
    """

    def __init__(self, state_dim: int, latent_dim: int, hidden: int = 100, layers: int = 5) -> None:
        super().__init__()
        self.encoder = make_network(state_dim, hidden, layers, 2 * latent_dim)
        self.dynamics = make_network(latent_dim, hidden, layers, latent_dim)
        self.decoder = make_network(latent_dim, hidden, layers, state_dim)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log standard deviation of ``rho(z | x)``, a diagonal Gaussian.

        :param x: states, shape ``(..., state_dim)``
        """
        mean, log_std = self.encoder(x).chunk(2, dim=-1)
        # bounded so that exp() stays finite whatever the optimizer does
        return mean, 5.0 * torch.tanh(log_std / 5.0)

    def predict(self, z: torch.Tensor) -> torch.Tensor:
        """The next latent, ``z + f(z)``.

        :param z: latents, shape ``(..., latent_dim)``
        """
        return z + self.dynamics(z)

    def loss(self, x: torch.Tensor, x_next: torch.Tensor, kl_weight: float, latent_weight: float) -> torch.Tensor:
        """The mean loss of a batch of transitions (see the module's docstring).

        :param x: states, shape ``(batch, state_dim)``
        :param x_next: the states that follow, same shape
        :param kl_weight: ``beta``
        :param latent_weight: ``gamma``
        """
        mean, log_std = self.encode(x)
        z = mean + log_std.exp() * torch.randn_like(mean)
        z_next = self.predict(z)
        # -ln p(x' | z') of a unit-variance Gaussian decoder, constants dropped
        reconstruction = 0.5 * (self.decoder(z_next) - x_next).square().sum(-1)
        kl = 0.5 * (mean.square() + (2.0 * log_std).exp() - 1.0 - 2.0 * log_std).sum(-1)
        # the bootstrapped target: the encoder's own distribution of the next state
        target_mean, target_log_std = self.encode(x_next)
        latent_nll = (0.5 * ((z_next - target_mean) / target_log_std.exp()).square() + target_log_std).sum(-1)
        return (reconstruction + kl_weight * kl + latent_weight * latent_nll).mean()


def windows(trajectories: torch.Tensor, horizon: int) -> torch.Tensor:
    """The trajectories cut into consecutive windows of ``horizon + 1`` states (a leftover tail is dropped).

    :param trajectories: shape ``(trajectories, length, state_dim)``
    :param horizon: steps predicted from each window's first state
    :return: shape ``(windows, horizon + 1, state_dim)``
    """
    length = trajectories.shape[1]
    if not 1 <= horizon < length:
        raise ValueError(f"horizon={horizon} must be in [1, {length - 1}] for trajectories of {length} states")
    starts = range(0, length - horizon, horizon)
    return torch.cat([trajectories[:, start : start + horizon + 1] for start in starts])


@torch.no_grad()
def evaluate(model: LatentDynamics, trajectories: torch.Tensor, horizon: int) -> dict[str, float]:
    """The four prediction errors on whole trajectories (see the module's docstring).

    :param model: the trained model
    :param trajectories: standardized states, shape ``(trajectories, length, state_dim)``
    :param horizon: ``T``: the T-step errors predict ``T`` states from the first of each window of
        ``T + 1`` (see :func:`windows`)
    """
    latents, _ = model.encode(trajectories)
    latent_variance = latents.reshape(-1, latents.shape[-1]).var(dim=0).sum().clamp_min(1e-12)
    one_step = model.predict(latents[:, :-1])
    states = windows(trajectories, horizon)
    window_latents = windows(latents, horizon)
    z = window_latents[:, 0]
    rollout = []
    for _ in range(horizon):
        z = model.predict(z)
        rollout.append(z)
    t_step = torch.stack(rollout, dim=1)
    return {
        "state_1step": float((model.decoder(one_step) - trajectories[:, 1:]).square().mean()),
        "state_Tstep": float((model.decoder(t_step) - states[:, 1:]).square().mean()),
        "latent_1step": float((one_step - latents[:, 1:]).square().sum(-1).mean() / latent_variance),
        "latent_Tstep": float((t_step - window_latents[:, 1:]).square().sum(-1).mean() / latent_variance),
    }


def train(
    variant: Variant, seed: int, config: Config, on_window: Callable[[int], None] | None = None
) -> tuple[dict[str, Any], pd.DataFrame]:
    """Train one model with one variant and measure its prediction errors on the held-out trajectories.

    :param variant: the optimizer variant
    :param seed: seed of the networks' initialization and the encoder's samples, and of the batches: two
        streams (``stream_seeds``)
    :param config: the model, data and schedule
    :param on_window: called with the number of updates of each logged window
    :return: the run's row (``variant``, ``seed``, ``updates``, ``wall_s`` and the four errors) and its
        curves, one row per window: ``step``, ``loss`` (mean over the window), ``replacement_rate``,
        and the four errors where the window ends with an evaluation
    """
    train_states, test_states = (torch.from_numpy(a) for a in make_dataset(config.data))
    state_dim = train_states.shape[-1]
    x, x_next = train_states[:, :-1].reshape(-1, state_dim), train_states[:, 1:].reshape(-1, state_dim)
    started = time.perf_counter()
    rows = []
    # the model and its samples draw from the global generator: seed it without touching the caller's state
    model_seed, data_seed = stream_seeds(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(model_seed)
        model = LatentDynamics(state_dim, config.latent_dim, config.hidden, config.layers)
        optimizer = variant.make(list(model.parameters()), config.lr, config.betas)
        optimizer.replacement_rate()
        batches = torch.Generator().manual_seed(data_seed)
        loss_sum, window = 0.0, 0
        for step in range(1, config.updates + 1):
            index = torch.randint(len(x), (config.batch_size,), generator=batches)
            loss = model.loss(x[index], x_next[index], config.kl_weight, config.latent_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            loss_sum += loss.item()
            window += 1
            if step % config.log_every == 0 or step == config.updates:
                row: dict[str, Any] = {
                    "variant": variant.name,
                    "seed": seed,
                    "step": step,
                    "loss": loss_sum / window,
                    "replacement_rate": optimizer.replacement_rate(),
                }
                if step % config.eval_every == 0 or step == config.updates:
                    model.eval()
                    row.update(evaluate(model, test_states, config.horizon))
                    model.train()
                rows.append(row)
                if on_window is not None:
                    on_window(window)
                loss_sum, window = 0.0, 0
    curves = pd.DataFrame(rows)
    final = {name: curves[name].iloc[-1] for name, _ in METRICS}
    result = {"variant": variant.name, "seed": seed, "updates": config.updates, "wall_s": time.perf_counter() - started}
    return {**result, **final}, curves


def _train_in_process(variant: Variant, seed: int, config: Config) -> tuple[dict[str, Any], pd.DataFrame]:
    # a worker of its own: one thread, so that --jobs processes share the cores without oversubscribing them
    torch.set_num_threads(1)
    return train(variant, seed, config)


def run_all(
    variants: Sequence[Variant], seeds: Sequence[int], config: Config, jobs: int = 1, progress: bool = False
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Train every variant with every seed, in ``jobs`` processes.

    :param variants: the variants
    :param seeds: one run per seed and variant
    :param config: the model, data and schedule
    :param jobs: parallel processes; 1 trains in this process
    :param progress: show a progress bar over all updates
    :return: ``(runs, curves)``, in the order of the variants and seeds
    """
    grid = [(variant, seed) for variant in variants for seed in seeds]
    results: dict[tuple[str, int], tuple[dict[str, Any], pd.DataFrame]] = {}
    with tqdm(total=len(grid) * config.updates, desc="latent", unit="update", unit_scale=True, disable=not progress) as bar:
        if jobs <= 1:
            for variant, seed in grid:
                bar.set_postfix_str(f"{variant.name} seed {seed}")
                results[variant.name, seed] = train(variant, seed, config, on_window=bar.update)
        else:
            # spawn: a forked child would inherit torch's thread pool in an undefined state
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
                futures = {pool.submit(_train_in_process, v, s, config): (v.name, s) for v, s in grid}
                for future in as_completed(futures):
                    results[futures[future]] = future.result()
                    bar.update(config.updates)
    ordered = [results[variant.name, seed] for variant, seed in grid]
    runs = pd.DataFrame([row for row, _ in ordered])
    curves = pd.concat([frame for _, frame in ordered], ignore_index=True)
    return runs, curves
