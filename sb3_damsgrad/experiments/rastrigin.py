"""The paper's non-convex benchmark (Fig. 2): the 2-D Rastrigin function, started from (-3, 5).

``L(x) = 20 + sum_i (x_i^2 - 10 cos(2 pi x_i))`` has its global minimum ``L = 0`` at (0, 0) and a
local minimum near every integer point. For each optimizer variant, Optuna tunes the learning rate
(and ``k_dof`` for the t-variants) to minimize the distance to (0, 0) after a fixed number of steps;
the best trajectory of each variant is drawn on the contour of ``L``::

    python -m sb3_damsgrad rastrigin --output-dir docs/results/rastrigin
    python -m sb3_damsgrad rastrigin --variants amsgrad td-amsgrad --trials 50 --steps 1000

writes ``rastrigin.png`` (one panel per variant), ``rastrigin.csv`` and ``rastrigin.md`` (best
``lr``, ``k_dof``, final point, final distance to (0, 0)).

The trajectories are chaotic at the learning rates that escape the local minima: a change in the
last bit of one step can decide which basin a run ends in. :func:`optimize` therefore pins float64
and the per-tensor implementation path.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
import torch
from matplotlib.axes import Axes
from matplotlib.contour import QuadContourSet
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from tqdm.auto import tqdm

from sb3_damsgrad.experiments.common.arguments import non_negative_int, positive_int
from sb3_damsgrad.experiments.common.output import add_output_options, resolve_output_dir
from sb3_damsgrad.experiments.common.tables import markdown_table
from sb3_damsgrad.experiments.common.variants import display_name
from sb3_damsgrad.optim.presets import PRESETS, preset, preset_hyperparameters

__all__ = [
    "START",
    "TunedVariant",
    "add_arguments",
    "main",
    "optimize",
    "rastrigin",
    "rastrigin_grad",
    "run",
    "tune",
]

#: the paper's initial point
START = (-3.0, 5.0)
#: default search ranges (log-uniform) of the learning rate and of t-Adam's ``k_dof``
LR_RANGE = (1e-3, 10.0)
K_DOF_RANGE = (0.1, 100.0)
#: a run counts as having reached the global minimum when it ends this close to (0, 0)
REACHED = 1e-3
#: the files whose presence makes a folder one of results
RESULTS = ("rastrigin.md", "rastrigin.csv", "rastrigin.png")


def rastrigin(x: torch.Tensor) -> torch.Tensor:
    """The 2-D Rastrigin function over the last dimension of ``x``.

    :param x: points, shape ``(..., 2)``
    :return: ``20 + sum_i (x_i^2 - 10 cos(2 pi x_i))``, shape ``(...)``
    """
    return 20.0 + (x.square() - 10.0 * torch.cos(2.0 * math.pi * x)).sum(dim=-1)


def rastrigin_grad(x: torch.Tensor) -> torch.Tensor:
    """The gradient of :func:`rastrigin`: ``2 x + 20 pi sin(2 pi x)``.

    :param x: points, shape ``(..., 2)``
    """
    return 2.0 * x + 20.0 * math.pi * torch.sin(2.0 * math.pi * x)


def default_k_dof(variant: str) -> float:
    """The ``k_dof`` a preset uses unless told otherwise (``math.inf`` for the variants without t-momentum).

    :param variant: a preset name
    """
    return preset_hyperparameters(variant)[1]


def optimize(
    variant: str,
    lr: float,
    k_dof: float | None = None,
    steps: int = 3000,
    start: Sequence[float] = START,
) -> torch.Tensor:
    """Minimize the Rastrigin function with one optimizer variant, from ``start``.

    :param variant: a preset name (see :data:`~sb3_damsgrad.PRESETS`)
    :param lr: learning rate
    :param k_dof: t-Adam's degrees of freedom; ``None`` keeps the preset's default
    :param steps: number of optimizer steps
    :param start: the initial point
    :return: the trajectory, float64 of shape ``(steps + 1, 2)``, starting with ``start``
    """
    x = torch.tensor(start, dtype=torch.float64)
    # the gradient is written in place each step: the closed form is exact and several times faster than autograd
    grad = x.grad = torch.zeros_like(x)
    kwargs: dict[str, Any] = {} if k_dof is None else {"k_dof": k_dof}
    # the trajectory is chaotic, so the arithmetic is pinned: the per-tensor path, never the fused kernel
    optimizer = preset(variant)([x], lr=lr, foreach=False, fused=False, track_replacements=False, **kwargs)
    trajectory = torch.empty(steps + 1, 2, dtype=torch.float64)
    trajectory[0] = x
    for step in range(1, steps + 1):
        grad.copy_(rastrigin_grad(x))
        optimizer.step()
        trajectory[step] = x
    return trajectory


@dataclass
class TunedVariant:
    """The best trial of one variant.

    :param variant: the preset name
    :param lr: best learning rate
    :param k_dof: best ``k_dof`` (the preset's default where it was not tuned)
    :param trajectory: the trajectory of the best trial, shape ``(steps + 1, 2)``
    :param n_trials: number of Optuna trials
    :param n_reached: number of trials that ended within :data:`REACHED` of (0, 0)
    """

    variant: str
    lr: float
    k_dof: float
    trajectory: torch.Tensor
    n_trials: int
    n_reached: int

    @property
    def final_point(self) -> tuple[float, float]:
        """The last point of the trajectory."""
        x1, x2 = self.trajectory[-1].tolist()
        return x1, x2

    @property
    def final_distance(self) -> float:
        """Euclidean distance of the last point to the global minimum (0, 0)."""
        return float(torch.linalg.vector_norm(self.trajectory[-1]))

    @property
    def closest(self) -> tuple[float, int]:
        """The smallest distance to (0, 0) along the trajectory, and the step that reached it."""
        distances = torch.linalg.vector_norm(self.trajectory, dim=1).nan_to_num(math.inf)
        step = int(torch.argmin(distances))
        return float(distances[step]), step

    @property
    def final_loss(self) -> float:
        """The Rastrigin function at the last point."""
        return float(rastrigin(self.trajectory[-1]))


def tune(
    variant: str,
    n_trials: int = 60,
    steps: int = 3000,
    seed: int = 0,
    lr_range: tuple[float, float] = LR_RANGE,
    k_dof_range: tuple[float, float] = K_DOF_RANGE,
    callback: Callable[[optuna.Study, optuna.trial.FrozenTrial], None] | None = None,
) -> TunedVariant:
    """Tune ``lr`` (and ``k_dof`` for t-variants) of one variant with Optuna's TPE sampler.

    The objective is the distance to (0, 0) after ``steps`` steps from :data:`START`.

    :param variant: a preset name
    :param n_trials: number of trials
    :param steps: optimizer steps per trial
    :param seed: seed of the TPE sampler
    :param lr_range: search range of the learning rate (log-uniform)
    :param k_dof_range: search range of ``k_dof`` (log-uniform), for the variants with t-momentum
    :param callback: called after each trial, as Optuna's ``callbacks``
    """
    tunes_k_dof = math.isfinite(default_k_dof(variant))

    def objective(trial: optuna.Trial) -> float:
        lr = trial.suggest_float("lr", *lr_range, log=True)
        k_dof = trial.suggest_float("k_dof", *k_dof_range, log=True) if tunes_k_dof else None
        distance = float(torch.linalg.vector_norm(optimize(variant, lr, k_dof, steps)[-1]))
        # a diverged run is the worst outcome, not a failed trial
        return distance if math.isfinite(distance) else math.inf

    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed))
    study.optimize(objective, n_trials=n_trials, callbacks=[callback] if callback is not None else None)
    best = study.best_trial
    k_dof = best.params["k_dof"] if tunes_k_dof else default_k_dof(variant)
    return TunedVariant(
        variant=variant,
        lr=best.params["lr"],
        k_dof=k_dof,
        trajectory=optimize(variant, best.params["lr"], best.params.get("k_dof"), steps),
        n_trials=n_trials,
        n_reached=sum(1 for t in study.trials if t.value is not None and t.value < REACHED),
    )


def results_table(tuned: Sequence[TunedVariant], steps: int) -> pd.DataFrame:
    """One row per variant: best hyperparameters, final point and distance to (0, 0).

    :param tuned: the tuned variants
    :param steps: optimizer steps per trial
    """
    rows = []
    for result in tuned:
        x1, x2 = result.final_point
        closest_distance, closest_step = result.closest
        rows.append(
            {
                "variant": result.variant,
                "lr": result.lr,
                "k_dof": result.k_dof,
                "final_x1": x1,
                "final_x2": x2,
                "final_distance": result.final_distance,
                "final_loss": result.final_loss,
                "reached": result.final_distance < REACHED,
                "closest_distance": closest_distance,
                "closest_step": closest_step,
                "trials_reached": result.n_reached,
                "trials": result.n_trials,
                "steps": steps,
            }
        )
    return pd.DataFrame(rows)


#: half-width of the plotted square: the usual domain [-5.12, 5.12]^2 of the Rastrigin function
VIEW = 5.5


def _draw_contour(ax: Axes, limit: float, resolution: int) -> QuadContourSet:
    grid = np.linspace(-limit, limit, resolution)
    xx, yy = np.meshgrid(grid, grid)
    zz = rastrigin(torch.from_numpy(np.stack([xx, yy], axis=-1))).numpy()
    return ax.contourf(xx, yy, zz, levels=30, cmap="viridis")


def plot_trajectories(tuned: Sequence[TunedVariant], path: Path) -> None:
    """Draw each variant's best trajectory on the contour of the Rastrigin function, one panel each.

    Every panel shows the same square around (0, 0); a trajectory that leaves it is drawn whole in
    an inset.

    :param tuned: the tuned variants
    :param path: the PNG to write
    """
    columns = min(3, len(tuned))
    rows = math.ceil(len(tuned) / columns)
    # Figure without pyplot: the Agg canvas, and no global backend state
    figure = Figure(figsize=(4.8 * columns + 0.8, 5.2 * rows), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False)
    for ax in axes.flat[len(tuned) :]:
        ax.set_visible(False)
    contours = []
    for ax, result in zip(axes.flat, tuned):
        points = result.trajectory.numpy()
        finite = points[np.isfinite(points).all(axis=1)]
        contours.append(_draw_contour(ax, VIEW, 500))
        ax.plot(finite[:, 0], finite[:, 1], color="red", linewidth=1.0, alpha=0.9)
        ax.plot(*START, marker="o", color="white", markeredgecolor="black", linestyle="none", label="start (-3, 5)")
        ax.plot(*finite[-1], marker="X", color="red", markeredgecolor="white", markersize=9, linestyle="none", label="end")
        ax.plot(0.0, 0.0, marker="*", color="gold", markeredgecolor="black", markersize=12, linestyle="none", label="(0, 0)")
        ax.set_xlim(-VIEW, VIEW)
        ax.set_ylim(-VIEW, VIEW)
        extent = float(np.abs(finite).max())
        if extent > VIEW:
            inset = ax.inset_axes((0.6, 0.02, 0.38, 0.38))
            _draw_contour(inset, 1.05 * extent, 200)
            inset.plot(finite[:, 0], finite[:, 1], color="red", linewidth=0.6)
            inset.add_patch(Rectangle((-VIEW, -VIEW), 2 * VIEW, 2 * VIEW, fill=False, edgecolor="white", linewidth=0.8))
            inset.set_title(f"whole path, |x_i| up to {extent:.3g}", fontsize=7, color="white", pad=2, y=0.82)
            inset.tick_params(labelsize=6, colors="white")
            inset.set_aspect("equal")
        k_dof = "" if math.isinf(result.k_dof) else f", k_dof={result.k_dof:.3g}"
        closest_distance, closest_step = result.closest
        ax.set_title(
            f"{display_name(result.variant)}: lr={result.lr:.3g}{k_dof}\n"
            f"distance to (0, 0) after {len(points) - 1} steps: {result.final_distance:.2g}\n"
            f"closest: {closest_distance:.2g} at step {closest_step}",
            fontsize=10,
        )
        ax.set_aspect("equal")
        ax.set_xlabel("$x_1$")
        ax.set_ylabel("$x_2$")
    figure.colorbar(contours[0], ax=axes.ravel().tolist(), shrink=0.6, label="L(x)")
    axes.flat[0].legend(loc="lower left", fontsize=8, framealpha=0.8)
    figure.suptitle("Rastrigin function from (-3, 5): best trajectory of each optimizer (tuned by Optuna TPE)")
    figure.savefig(path, dpi=110)


def run(
    output_dir: str | Path,
    variants: Sequence[str] = tuple(PRESETS),
    n_trials: int = 60,
    steps: int = 3000,
    seed: int = 0,
    lr_range: tuple[float, float] = LR_RANGE,
    k_dof_range: tuple[float, float] = K_DOF_RANGE,
    progress: bool = False,
) -> pd.DataFrame:
    """Tune every variant, then write ``rastrigin.png``, ``rastrigin.csv`` and ``rastrigin.md``.

    :param output_dir: folder for the outputs (created if missing)
    :param variants: preset names
    :param n_trials: Optuna trials per variant
    :param steps: optimizer steps per trial
    :param seed: seed of the TPE sampler (the same for every variant)
    :param lr_range: search range of the learning rate (log-uniform)
    :param k_dof_range: search range of ``k_dof`` (log-uniform), for the variants with t-momentum
    :param progress: show a progress bar over all trials
    :return: the results table (see :func:`results_table`)
    """
    for variant in variants:
        preset(variant)  # unknown names fail before any trial runs
    output = Path(output_dir)
    output.mkdir(parents=True, exist_ok=True)
    tuned = []
    with tqdm(total=len(variants) * n_trials, desc="rastrigin", unit="trial", disable=not progress) as bar:
        for variant in variants:
            bar.set_postfix_str(variant)

            def advance(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
                bar.update()

            tuned.append(tune(variant, n_trials, steps, seed, lr_range, k_dof_range, callback=advance))
    table = results_table(tuned, steps)
    table.to_csv(output / "rastrigin.csv", index=False)
    plot_trajectories(tuned, output / "rastrigin.png")
    (output / "rastrigin.md").write_text(report(table, n_trials, steps, seed, lr_range, k_dof_range))
    return table


def report(
    table: pd.DataFrame,
    n_trials: int,
    steps: int,
    seed: int,
    lr_range: tuple[float, float],
    k_dof_range: tuple[float, float],
) -> str:
    """The markdown report: the setup and the results table.

    :param table: the results table (see :func:`results_table`)
    :param n_trials: Optuna trials per variant
    :param steps: optimizer steps per trial
    :param seed: seed of the TPE sampler
    :param lr_range: search range of the learning rate
    :param k_dof_range: search range of ``k_dof``
    """
    shown = table.assign(
        variant=table["variant"].map(display_name),
        reached=table["reached"].map({True: "yes", False: "no"}),
        trials_reached=[f"{n}/{total}" for n, total in zip(table["trials_reached"], table["trials"])],
    ).drop(columns=["trials", "steps"])
    return (
        "# Rastrigin benchmark (paper Fig. 2)\n\n"
        f"From (-3, 5), {steps} steps per trial, float64. Optuna TPE (seed {seed}), {n_trials} trials per "
        f"variant, lr log-uniform in [{lr_range[0]:g}, {lr_range[1]:g}], k_dof (t-variants only) log-uniform "
        f"in [{k_dof_range[0]:g}, {k_dof_range[1]:g}]; objective: distance to (0, 0) after the last step. "
        f"`reached`: the best trial ends within {REACHED:g} of (0, 0); `closest_distance` / `closest_step`: "
        f"where its trajectory came closest to (0, 0); `trials_reached`: how many trials ended within "
        f"{REACHED:g}.\n\n" + markdown_table(shown)
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of the ``rastrigin`` subcommand.

    :param parser: the subcommand's parser
    """
    add_output_options(parser, "rastrigin")
    parser.add_argument("--variants", nargs="+", choices=list(PRESETS), default=list(PRESETS), metavar="NAME", help="presets")
    parser.add_argument("--trials", type=positive_int, default=60, help="Optuna trials per variant")
    parser.add_argument("--steps", type=positive_int, default=3000, help="optimizer steps per trial")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seed of the TPE sampler")
    parser.add_argument(
        "--lr-range", type=float, nargs=2, default=LR_RANGE, metavar=("LOW", "HIGH"), help="the tuned lr's range (log)"
    )
    parser.add_argument(
        "--k-dof-range", type=float, nargs=2, default=K_DOF_RANGE, metavar=("LOW", "HIGH"),
        help="the tuned k_dof's range (log; the t-variants)",
    )  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def main(args: argparse.Namespace) -> int:
    """Run the ``rastrigin`` subcommand and print each variant's final distance to (0, 0).

    :param args: the parsed options (see :func:`add_arguments`)
    :return: the exit status
    """
    for option, (low, high) in (("--lr-range", args.lr_range), ("--k-dof-range", args.k_dof_range)):
        if not 0 < low <= high < math.inf:  # both are searched on a log scale
            print(
                f"sb3-damsgrad rastrigin: error: {option} {low:g} {high:g} must satisfy 0 < LOW <= HIGH < inf", file=sys.stderr
            )
            return 2
    try:
        output_dir = resolve_output_dir(args, "rastrigin", RESULTS)
    except ValueError as error:
        print(f"sb3-damsgrad rastrigin: error: {error}", file=sys.stderr)
        return 2
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    table = run(
        output_dir,
        variants=args.variants,
        n_trials=args.trials,
        steps=args.steps,
        seed=args.seed,
        lr_range=(args.lr_range[0], args.lr_range[1]),
        k_dof_range=(args.k_dof_range[0], args.k_dof_range[1]),
        progress=not args.no_progress,
    )
    for row in table.itertuples(index=False):
        k_dof = "" if math.isinf(row.k_dof) else f", k_dof={row.k_dof:.4g}"
        print(
            f"{display_name(row.variant):>11}: final distance to (0, 0) = {row.final_distance:.3g} "
            f"at ({row.final_x1:.4g}, {row.final_x2:.4g}) with lr={row.lr:.4g}{k_dof} "
            f"(closest {row.closest_distance:.2g} at step {row.closest_step})"
        )
    print()
    print((output_dir / "rastrigin.md").read_text())
    print(f"wrote {output_dir}/rastrigin.png, rastrigin.csv, rastrigin.md")
    return 0
