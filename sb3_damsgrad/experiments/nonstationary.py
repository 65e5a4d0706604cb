"""A supervised problem whose target scale jumps during training: AMSGrad's v_max against d-AmsGrad's.

An MLP as in the paper (5 hidden layers of 100, LayerNorm, Swish/SiLU) regresses a fixed random
function of its input, ``y = scale * f(x)`` with fresh samples every step, where ``scale`` changes
from phase to phase (by default 1, then 10, then 0.1, then 1 again). After the jump to 10 the second
momentum ``v`` grows about a hundredfold, so AMSGrad's ``v_max`` keeps it; once the scale drops,
``v`` falls far below ``v_max`` and AMSGrad never replaces ``v_max`` again (its effective learning
rate stays that of the x10 phase), while d-AmsGrad's ``v_max`` decays by ``beta3`` each step and is
replaced again after about ``ln(v_max / v) / (1 - beta3)`` steps. ``beta3 <= beta2`` is Adam
(always replaced)::

    python -m sb3_damsgrad nonstationary --output-dir docs/results/nonstationary
    python -m sb3_damsgrad nonstationary --variants amsgrad d-amsgrad --beta3 0.9995 0.9999 --seeds 2

writes ``curves.csv`` (per logging window: loss, loss / scale^2, replacement rate), ``summary.csv``,
``nonstationary.png`` and ``nonstationary.md`` (loss and replacement rate per phase and variant,
next to each run's number of updates and ``1 / (1 - beta3)``).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure
from matplotlib.transforms import blended_transform_factory
from torch import nn
from tqdm.auto import tqdm

from sb3_damsgrad.experiments.common.arguments import positive_int
from sb3_damsgrad.experiments.common.networks import make_network
from sb3_damsgrad.experiments.common.output import add_output_options, resolve_output_dir
from sb3_damsgrad.experiments.common.seeds import add_seed_options, check_seeds, seeds_from_args, stream_seeds
from sb3_damsgrad.experiments.common.tables import markdown_table
from sb3_damsgrad.experiments.common.variants import (
    Variant,
    add_variant_options,
    display_name,
    expand_variants,
    parse_variant,
    timescale,
)
from sb3_damsgrad.optim.damsgrad import validate_learning
from sb3_damsgrad.optim.presets import PRESETS

__all__ = [
    "RESULTS",
    "Config",
    "RandomFunction",
    "add_arguments",
    "main",
    "run",
    "summarize",
    "train",
]

#: default target scale of each phase
SCALES = (1.0, 10.0, 0.1, 1.0)
#: default extra beta3 values, added as d-AmsGrad and td-AmsGrad variants. The paper's 0.99999 forgets
#: on a timescale of 1e5 updates, far beyond a minute-long run; 1 / (1 - 0.9992) = 1250 updates, still
#: slower than beta2's 1000, lets v_max follow the drop within the default schedule
EXTRA_BETA3 = (0.9992,)
#: the files whose presence makes a folder one of results
RESULTS = ("nonstationary.md", "curves.csv", "summary.csv")


@dataclass(frozen=True)
class Config:
    """The regression problem and its training schedule.

    :param scales: target scale of each phase
    :param steps_per_phase: optimizer updates per phase
    :param lr: learning rate (the paper's 3e-4)
    :param betas: ``(beta1, beta2)`` of every variant (the paper's defaults)
    :param batch_size: fresh samples per update
    :param input_dim: input dimension of the regressed function
    :param hidden: units per hidden layer
    :param layers: number of hidden layers
    :param n_features: random Fourier features of the regressed function
    :param log_every: updates per logged window (windows also end at each phase's end)
    :param target_seed: seed of the regressed function (the same for every run)
    """

    scales: tuple[float, ...] = SCALES
    steps_per_phase: int = 1250
    lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 64
    input_dim: int = 4
    hidden: int = 100
    layers: int = 5
    n_features: int = 16
    log_every: int = 50
    target_seed: int = 1234

    def __post_init__(self) -> None:
        if not self.scales or not all(0 < s < math.inf for s in self.scales):
            raise ValueError(f"scales={self.scales!r} must be positive, finite and not empty")
        for name in ("steps_per_phase", "batch_size", "input_dim", "hidden", "layers", "n_features", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        validate_learning(self.lr, self.betas)

    @property
    def total_steps(self) -> int:
        """Optimizer updates per run."""
        return self.steps_per_phase * len(self.scales)


class RandomFunction(nn.Module):
    """A fixed smooth random function ``f(x) = sum_j a_j sin(w_j . x + b_j)`` of variance about 1 for ``x ~ N(0, I)``.

    :param input_dim: dimension of ``x``
    :param n_features: number of sine features
    :param seed: seed of ``w``, ``b`` and ``a``
    """

    frequencies: torch.Tensor
    phases: torch.Tensor
    weights: torch.Tensor

    def __init__(self, input_dim: int, n_features: int, seed: int) -> None:
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        self.register_buffer("frequencies", torch.randn(input_dim, n_features, generator=generator))
        self.register_buffer("phases", 2.0 * math.pi * torch.rand(n_features, generator=generator))
        # each feature has variance 1/2, so weights of variance 2/F give f a variance of about 1
        self.register_buffer("weights", torch.randn(n_features, 1, generator=generator) * math.sqrt(2.0 / n_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``f(x)``, shape ``(batch, 1)``.

        :param x: inputs, shape ``(batch, input_dim)``
        """
        return torch.sin(x @ self.frequencies + self.phases) @ self.weights


def train(
    variant: Variant,
    seed: int,
    config: Config,
    on_window: Callable[[int], None] | None = None,
) -> pd.DataFrame:
    """Train one network with one variant through every phase.

    :param variant: the optimizer variant
    :param seed: seed of the network's initialization and of the samples, two streams (``stream_seeds``)
    :param config: the problem and schedule
    :param on_window: called with the number of updates of each logged window
    :return: one row per window: ``variant``, ``seed``, ``step`` (updates at the window's end),
        ``updates`` (in the window), ``phase``, ``scale``, ``loss`` (mean MSE), ``normalized_loss``
        (``loss / scale^2``), ``replacement_rate`` (fraction of elements whose ``v_max`` was replaced)
    """
    target = RandomFunction(config.input_dim, config.n_features, config.target_seed)
    model_seed, data_seed = stream_seeds(seed)
    # the network draws its initialization from the global generator: seed it without touching the caller's state
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(model_seed)
        network = make_network(config.input_dim, config.hidden, config.layers)
    optimizer = variant.make(list(network.parameters()), config.lr, config.betas)
    optimizer.replacement_rate()  # the window starts at the first update
    samples = torch.Generator().manual_seed(data_seed)
    rows = []
    step = 0
    for phase, scale in enumerate(config.scales):
        loss_sum = 0.0
        window = 0
        for step_in_phase in range(1, config.steps_per_phase + 1):
            x = torch.randn(config.batch_size, config.input_dim, generator=samples)
            with torch.no_grad():
                y = scale * target(x)
            loss = nn.functional.mse_loss(network(x), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            window += 1
            loss_sum += loss.item()
            if step_in_phase % config.log_every == 0 or step_in_phase == config.steps_per_phase:
                mean_loss = loss_sum / window
                rows.append(
                    {
                        "variant": variant.name,
                        "seed": seed,
                        "step": step,
                        "updates": window,
                        "phase": phase,
                        "scale": scale,
                        "loss": mean_loss,
                        "normalized_loss": mean_loss / scale**2,
                        "replacement_rate": optimizer.replacement_rate(),
                    }
                )
                if on_window is not None:
                    on_window(window)
                loss_sum = 0.0
                window = 0
    return pd.DataFrame(rows)


def _weighted_mean(frame: pd.DataFrame, column: str) -> float:
    return float(np.average(frame[column], weights=frame["updates"]))


def end_updates(config: Config) -> int:
    """The updates at the end of each phase that the ``*_end`` columns of :func:`summarize` cover:
    the logged windows that end in the phase's last tenth (at least one window).

    :param config: the problem and schedule of the runs
    """
    tenth = max(config.log_every, config.steps_per_phase // 10)
    # windows end every log_every updates into the phase, and at its end
    first = max(config.steps_per_phase - tenth, 0) // config.log_every * config.log_every
    return config.steps_per_phase - first


def summarize(curves: pd.DataFrame, config: Config) -> pd.DataFrame:
    """Normalized loss (loss / scale^2, as in ``curves.csv``) and replacement rate per variant and
    phase, averaged over seeds.

    ``*_end`` columns cover the windows that end in the last tenth of the phase (at least one
    window; :func:`end_updates` counts their updates): where the phase ended up, rather than how it
    got there.

    :param curves: the windows of every run (see :func:`train`)
    :param config: the problem and schedule of the runs
    :return: one row per variant and phase, with the mean and the standard deviation over seeds
    """
    per_run = []
    for (variant, seed, phase), windows in curves.groupby(["variant", "seed", "phase"], sort=False):
        last_step = windows["step"].max()
        end = windows[windows["step"] > last_step - end_updates(config)]
        per_run.append(
            {
                "variant": variant,
                "seed": seed,
                "phase": phase,
                "scale": windows["scale"].iloc[0],
                "normalized_loss": _weighted_mean(windows, "normalized_loss"),
                "normalized_loss_end": _weighted_mean(end, "normalized_loss"),
                "rate": _weighted_mean(windows, "replacement_rate"),
                "rate_end": _weighted_mean(end, "replacement_rate"),
            }
        )
    runs = pd.DataFrame(per_run)
    columns = ["normalized_loss", "normalized_loss_end", "rate", "rate_end"]
    summary = runs.groupby(["variant", "phase", "scale"], sort=False)[columns].agg(["mean", "std"])
    summary.columns = [f"{name}_{stat}" for name, stat in summary.columns]
    return summary.reset_index()


def runs_table(variants: Sequence[Variant], seeds: Sequence[int], config: Config) -> pd.DataFrame:
    """Per variant: ``beta3``, its timescale ``1 / (1 - beta3)``, ``k_dof`` and the updates of each run.

    :param variants: the variants
    :param seeds: the seeds each variant ran with
    :param config: the problem and schedule
    """
    rows = [
        {
            **timescale(variant, config.betas),
            "updates per run": config.total_steps,
            "updates per phase": config.steps_per_phase,
            "runs (seeds)": len(seeds),
        }
        for variant in variants
    ]
    return pd.DataFrame(rows)


def phase_table(summary: pd.DataFrame, config: Config, quantity: str) -> pd.DataFrame:
    """A variant-by-phase table of ``"<mean over the phase> / <mean over its end>"`` (see :func:`end_updates`).

    :param summary: see :func:`summarize`
    :param config: the problem and schedule
    :param quantity: ``"normalized_loss"`` or ``"rate"``
    """
    table = {}
    for variant, rows in summary.groupby("variant", sort=False):
        cells = {}
        for row in rows.itertuples(index=False):
            phase = f"phase {row.phase + 1} (x{row.scale:g})"
            cells[phase] = f"{getattr(row, quantity + '_mean'):.3g} / {getattr(row, quantity + '_end_mean'):.3g}"
        table[display_name(str(variant))] = cells
    frame = pd.DataFrame.from_dict(table, orient="index")
    return frame.rename_axis("variant").reset_index()


def report(variants: Sequence[Variant], seeds: Sequence[int], config: Config, summary: pd.DataFrame) -> str:
    """The markdown report: the setup, the updates next to each ``beta3`` timescale, and the phase tables.

    :param variants: the variants
    :param seeds: the seeds
    :param config: the problem and schedule
    :param summary: see :func:`summarize`
    """
    scales = ", ".join(f"x{s:g}" for s in config.scales)
    lines = [
        "# Non-stationary regression: target scale jumps during training\n",
        f"An MLP ({config.layers} hidden layers of {config.hidden}, LayerNorm, SiLU) regresses a fixed random "
        f"function of {config.input_dim} inputs (variance about 1) times a scale that changes every "
        f"{config.steps_per_phase} updates: {scales}. Batch {config.batch_size} of fresh samples per update, "
        f"lr={config.lr:g}, betas={config.betas}, seeds {list(seeds)}. Loss is the MSE divided by scale^2, "
        "so phases compare; the replacement rate is the fraction of elements whose v_max was replaced by v_t.\n",
        f"Each run made **{config.total_steps} optimizer updates** ({config.steps_per_phase} per phase). "
        "d-AmsGrad forgets v_max on the timescale 1/(1-beta3): where that timescale is much longer than the "
        "updates after a drop of the scale, d-AmsGrad behaves like AMSGrad within this run.\n",
        markdown_table(runs_table(variants, seeds, config)),
        f"## Normalized loss per phase (mean over seeds): whole phase / its last {end_updates(config)} updates\n",
        markdown_table(phase_table(summary, config, "normalized_loss")),
        f"## v_max replacement rate per phase (mean over seeds): whole phase / its last {end_updates(config)} updates\n",
        markdown_table(phase_table(summary, config, "rate")),
    ]
    return "\n".join(lines)


def _color_key(variant: str) -> str:
    # a t-variant shares its color with the same variant without t-momentum, so the two panels compare
    base, _, suffix = variant.partition("(")
    plain = {"t-adam": "adam", "t-amsgrad": "amsgrad", "td-amsgrad": "d-amsgrad"}.get(base, base)
    return plain + ("(" + suffix if suffix else "")


def plot_curves(curves: pd.DataFrame, variants: Sequence[Variant], config: Config, path: Path) -> None:
    """Loss (mean and min-max band over seeds, log scale) and replacement rate over the updates.

    Variants without t-momentum on the left, the t-variants on the right.

    :param curves: the windows of every run (see :func:`train`)
    :param variants: the variants, in the order of the legend
    :param config: the problem and schedule
    :param path: the PNG to write
    """
    groups: dict[str, list[Variant]] = {"without t-momentum": [], "with t-momentum (k_dof finite)": []}
    for variant in variants:
        k_dof = variant.hyperparameters(config.betas)[1]
        groups["without t-momentum" if math.isinf(k_dof) else "with t-momentum (k_dof finite)"].append(variant)
    columns = [(title, members) for title, members in groups.items() if members]
    keys = list(dict.fromkeys(_color_key(v.name) for v in variants))
    colors = {key: f"C{i % 10}" for i, key in enumerate(keys)}
    # figure without pyplot: the Agg canvas, and no global backend state
    figure = Figure(figsize=(7.0 * len(columns), 8.0), layout="constrained")
    axes = figure.subplots(2, len(columns), squeeze=False, sharex=True)
    # smallest rate a window can show: one element of one update
    with torch.device("meta"):  # only its shapes: no memory, and no draw from the caller's RNG
        network = make_network(config.input_dim, config.hidden, config.layers)
    n_elements = sum(p.numel() for p in network.parameters())
    resolution = 1.0 / (n_elements * config.log_every)
    # the first windows after a jump reach 1e3 and would flatten the rest: they run off the top
    settled = (curves["step"] - 1) % config.steps_per_phase >= config.steps_per_phase // 10
    loss_top = 3.0 * float(curves[settled].groupby(["variant", "step"])["normalized_loss"].mean().max())
    for column, (title, members) in enumerate(columns):
        loss_ax, rate_ax = axes[0, column], axes[1, column]
        drawn: list[tuple[str, np.ndarray, np.ndarray]] = []
        for index, variant in enumerate(members):
            windows = curves[curves["variant"] == variant.name]
            by_step = windows.groupby("step")
            color = colors[_color_key(variant.name)]
            name = display_name(variant.name)
            label = name if variant.beta3 is not None else f"{name} (beta3={variant.hyperparameters(config.betas)[0]:g})"
            loss = by_step["normalized_loss"]
            rate = by_step["replacement_rate"]
            steps = np.asarray(loss.mean().index)
            means = (loss.mean().to_numpy(), rate.mean().to_numpy())
            # a curve on top of an earlier one (d-AmsGrad with a beta3 timescale beyond the run is AMSGrad)
            # is drawn thinner and dashed, so that both stay visible
            twin = next(
                (
                    other
                    for other, other_loss, other_rate in drawn
                    if len(other_loss) == len(means[0])
                    and np.allclose(other_loss, means[0], rtol=0.05)
                    and np.allclose(other_rate, means[1], rtol=0.15, atol=1e-6)
                ),
                None,
            )
            drawn.append((name, *means))
            width = max(1.0, 2.6 - 0.4 * index)
            style = "-" if twin is None else "--"
            if twin is not None:
                label += f", dashed: same curve as {twin}"
            loss_ax.plot(steps, means[0], color=color, linewidth=width, linestyle=style, label=label)
            loss_ax.fill_between(steps, loss.min(), loss.max(), color=color, alpha=0.2, linewidth=0)
            rate_ax.plot(steps, means[1], color=color, linewidth=width, linestyle=style, label=label)
            rate_ax.fill_between(steps, rate.min(), rate.max(), color=color, alpha=0.2, linewidth=0)
        loss_ax.set_yscale("log")
        loss_ax.set_ylim(top=loss_top)
        loss_ax.set_title(title)
        loss_ax.set_ylabel("MSE / scale$^2$")
        rate_ax.set_yscale("symlog", linthresh=resolution)
        rate_ax.set_ylim(0.0, 2.0)
        rate_ax.set_ylabel(f"v_max replacement rate per {config.log_every} updates\n(symlog, 0 at the bottom)")
        rate_ax.set_xlabel("optimizer updates")
        text_position = blended_transform_factory(loss_ax.transData, loss_ax.transAxes)
        for phase, scale in enumerate(config.scales):
            start = phase * config.steps_per_phase
            for ax in (loss_ax, rate_ax):
                if phase:
                    ax.axvline(start, color="gray", linestyle=":", linewidth=1.0)
            loss_ax.text(start + 0.5 * config.steps_per_phase, 0.97, f"target x{scale:g}", transform=text_position,
                         ha="center", va="top", fontsize=9, color="dimgray")  # fmt: skip
        # the rates leave the lower left empty (they start high), the losses do not
        rate_ax.legend(fontsize=8, loc="lower left")
        for ax in (loss_ax, rate_ax):
            ax.grid(True, which="major", alpha=0.3)
    figure.suptitle(
        f"Target scale jumps every {config.steps_per_phase} updates ({config.total_steps} per run), lr={config.lr:g}, "
        f"betas={config.betas}\nlines: mean over seeds {sorted(curves['seed'].unique().tolist())}, bands: min-max; "
        "the loss right after a jump runs off the top"
    )
    figure.savefig(path, dpi=110)


def run(
    output_dir: str | Path,
    variants: Sequence[Variant | str] = tuple(PRESETS),
    seeds: Sequence[int] = (0, 1, 2),
    config: Config | None = None,
    progress: bool = False,
) -> pd.DataFrame:
    """Train every variant with every seed, then write the curves, the summary, the figure and the report.

    The files: ``curves.csv``, ``summary.csv``, ``nonstationary.png`` and ``nonstationary.md``.

    :param output_dir: folder for the outputs (created if missing)
    :param variants: the variants, or their names (see :func:`parse_variant`)
    :param seeds: one run per seed and variant
    :param config: the problem and schedule; ``None`` for :class:`Config`'s defaults
    :param progress: show a progress bar over all updates
    :return: the per-phase summary (see :func:`summarize`)
    """
    config = Config() if config is None else config
    check_seeds(seeds)
    parsed = [v if isinstance(v, Variant) else parse_variant(v) for v in variants]
    output = Path(output_dir)
    output.mkdir(parents=True, exist_ok=True)
    curves = []
    total = len(parsed) * len(seeds) * config.total_steps
    with tqdm(total=total, desc="nonstationary", unit="update", unit_scale=True, disable=not progress) as bar:
        for variant in parsed:
            for seed in seeds:
                bar.set_postfix_str(f"{variant.name} seed {seed}")
                curves.append(train(variant, seed, config, on_window=bar.update))
    all_curves = pd.concat(curves, ignore_index=True)
    all_curves.to_csv(output / "curves.csv", index=False)
    summary = summarize(all_curves, config)
    summary.to_csv(output / "summary.csv", index=False)
    plot_curves(all_curves, parsed, config, output / "nonstationary.png")
    (output / "nonstationary.md").write_text(report(parsed, seeds, config, summary))
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of the ``nonstationary`` subcommand.

    :param parser: the subcommand's parser
    """
    defaults = Config()
    add_output_options(parser, "nonstationary")
    add_variant_options(parser, list(PRESETS), EXTRA_BETA3, swept="d-AmsGrad and td-AmsGrad variants")
    add_seed_options(parser, default=3)
    parser.add_argument("--steps", type=int, default=defaults.steps_per_phase, help="optimizer updates per phase")
    parser.add_argument("--scales", nargs="+", type=float, default=list(defaults.scales), help="target scale of each phase")
    parser.add_argument("--lr", type=float, default=defaults.lr, help="learning rate")
    parser.add_argument(
        "--betas", nargs=2, type=float, default=list(defaults.betas), metavar=("BETA1", "BETA2"),
        help="decay rates of the first and second momentum",
    )  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size, help="fresh samples per update")
    parser.add_argument("--hidden", type=int, default=defaults.hidden, help="units per hidden layer")
    parser.add_argument("--layers", type=int, default=defaults.layers, help="hidden layers")
    parser.add_argument("--input-dim", type=int, default=defaults.input_dim, help="input dimension of the target")
    parser.add_argument("--log-every", type=int, default=defaults.log_every, help="updates per logged window")
    threads_help = "torch CPU threads (a 100-wide MLP gains little from more)"
    parser.add_argument("--threads", type=positive_int, default=1, help=threads_help)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def main(args: argparse.Namespace) -> int:
    """Run the ``nonstationary`` subcommand and print the report.

    :param args: the parsed options (see :func:`add_arguments`)
    :return: the exit status
    """
    try:  # a bad option fails here, before any run starts
        config = Config(
            scales=tuple(args.scales),
            steps_per_phase=args.steps,
            lr=args.lr,
            betas=(args.betas[0], args.betas[1]),
            batch_size=args.batch_size,
            input_dim=args.input_dim,
            hidden=args.hidden,
            layers=args.layers,
            log_every=args.log_every,
        )
        seeds = seeds_from_args(args)
        output_dir = resolve_output_dir(args, "nonstationary", RESULTS)
    except ValueError as error:
        print(f"sb3-damsgrad nonstationary: error: {error}", file=sys.stderr)
        return 2
    variants = expand_variants(args.variants, args.beta3, betas=config.betas)
    for beta3 in args.beta3:
        if beta3 <= config.betas[1]:
            print(f"note: beta3={beta3:g} <= beta2={config.betas[1]:g} makes d-AmsGrad plain Adam")
    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        summary = run(output_dir, variants, seeds, config, progress=not args.no_progress)
    finally:
        torch.set_num_threads(threads)
    print(report(variants, seeds, config, summary))
    print(f"wrote {output_dir}/curves.csv, summary.csv, nonstationary.png, nonstationary.md")
    return 0
