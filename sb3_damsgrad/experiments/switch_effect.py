"""How much of a variant's gain over torch Adam on a non-stationary task comes from the switches.

A grid on a task of :mod:`sb3_damsgrad.envs` and the same grid on its fixed twin (the ``Fixed`` task:
the same phases, nothing changed) give, per seed and phase, each variant's difference to torch-adam
on both. Their difference by seed, ``(variant - torch-adam) on the task - (variant - torch-adam) on the
fixed task``, is the part of the gain that the switches bring: a variant that is simply a better (or
worse) optimizer here scores the same on both and gives 0. The tasks share the first phase (scale or
factor 1), so with the same seeds phase 0 gives exactly 0 (rl_zoo3 seeds the runs alike).

::

    python -m sb3_damsgrad.experiments.switch_effect docs/results/rl-nonstationary-sac \\
        docs/results/rl-nonstationary-sac-fixed

It writes ``switch_effect.md``, ``switch_effect_train.csv`` (training episodes) and
``switch_effect_eval.csv`` (evaluations) into the first folder, from the ``phase_scores.csv`` that
:func:`~sb3_damsgrad.experiments.nonstationary_rl.phase_report` writes into each; a fixed twin whose
``phase_schedules.csv`` switches at other steps is refused.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from sb3_damsgrad.experiments.common.tables import markdown_table
from sb3_damsgrad.experiments.nonstationary_rl import REFERENCE, paired_difference

__all__ = ["check_same_phases", "main", "switch_effect_table"]

COLUMNS = ["algo", "phase", "variant", "task_gain", "fixed_gain", "switch_effect", "ci_low", "ci_high", "higher_on_seeds"]


def _gains(scores: pd.DataFrame, column: str) -> dict[tuple[str, str, str], pd.Series]:
    """Per (algo, phase, variant): the variant's ``column`` minus torch-adam's, by seed."""
    gains = {}
    for (algo, phase), task in scores.groupby(["algo", "phase"], sort=False):
        by_variant = {v: g.set_index("seed")[column] for v, g in task.groupby("variant", sort=False)}
        if REFERENCE not in by_variant:
            continue
        for variant, values in by_variant.items():
            if variant != REFERENCE:
                common = values.index.intersection(by_variant[REFERENCE].index)
                gains[(algo, str(phase), variant)] = values[common] - by_variant[REFERENCE][common]
    return gains


def switch_effect_table(
    task: pd.DataFrame, fixed: pd.DataFrame, column: str = "train_return", reps: int = 2000, seed: int = 0
) -> pd.DataFrame:
    """Per algo, phase and variant run on both tasks: the mean gains over torch-adam on each, and the
    switch effect (their difference, paired by seed) with its 95% bootstrap CI over seeds.

    :param task: ``phase_scores.csv`` of the grid on the non-stationary task
    :param fixed: ``phase_scores.csv`` of the grid on its fixed twin
    :param column: ``"train_return"`` or ``"eval_return"``
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :raises ValueError: where no variant but torch-adam ran on both with a common seed
    """
    on_task, on_fixed = _gains(task, column), _gains(fixed, column)
    rows = []
    for key in (k for k in on_task if k in on_fixed):
        a, b = on_task[key], on_fixed[key]
        common = a.index.intersection(b.index)
        if len(common) == 0:
            continue
        effect, low, high, higher = paired_difference(a, b, reps, seed)
        rows.append(dict(zip(COLUMNS, [*key, a[common].mean(), b[common].mean(), effect, low, high, higher])))
    if not rows:
        raise ValueError(
            "no variant but torch-adam ran on both tasks with a common seed: each grid needs torch-adam and the variant"
        )
    return pd.DataFrame(rows, columns=COLUMNS)


def check_same_phases(task: pd.DataFrame, fixed: pd.DataFrame) -> None:
    """Refuse a fixed twin whose runs of an algo switch at other steps than the task's, or run for another
    number of steps: their phases would not pair.

    :param task: ``phase_schedules.csv`` of the grid on the non-stationary task
    :param fixed: ``phase_schedules.csv`` of the grid on its fixed twin
    :raises ValueError: naming the algo and both schedules
    """
    for algo, runs in task.groupby("algo", sort=False):
        twins = fixed[fixed["algo"] == algo]
        mine, theirs = ({f"{s} of {n}" for s, n in zip(frame["switches"], frame["steps"])} for frame in (runs, twins))
        if len(twins) and mine != theirs:
            raise ValueError(
                f"{algo}: the task's runs switch after steps {' / '.join(sorted(mine))}, the fixed twin's after "
                f"{' / '.join(sorted(theirs))}: the fixed twin must run the task's phases"
            )


def main(argv: list[str] | None = None) -> int:
    """``python -m sb3_damsgrad.experiments.switch_effect TASK FIXED``.

    :param argv: command-line arguments (default ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task_dir", type=Path, help="the grid's folder on the non-stationary task")
    parser.add_argument("fixed_dir", type=Path, help="the grid's folder on its fixed twin")
    parser.add_argument("--bootstrap-reps", type=int, default=2000, help="bootstrap replications of the CIs")
    args = parser.parse_args(argv)
    for folder in (args.task_dir, args.fixed_dir):
        for name in ("phase_scores.csv", "phase_schedules.csv"):
            if not (folder / name).is_file():
                raise ValueError(f"{folder}: no {name} (python -m sb3_damsgrad.experiments.nonstationary_rl writes it)")
    check_same_phases(*(pd.read_csv(folder / "phase_schedules.csv") for folder in (args.task_dir, args.fixed_dir)))
    task, fixed = (pd.read_csv(folder / "phase_scores.csv") for folder in (args.task_dir, args.fixed_dir))
    parts = ["# Switch effect\n\n"
             f"Each variant's gain over torch-adam on this task minus its gain on `{args.fixed_dir.name}` (the fixed twin), "
             "paired by seed: the mean over seeds and its 95% bootstrap CI. 0: the variant does as well (or as badly) "
             "without the switches. Written by `python -m sb3_damsgrad.experiments.switch_effect TASK FIXED`.\n"]  # fmt: skip
    for column, title in (("train_return", "Training episodes"), ("eval_return", "Evaluations")):
        table = switch_effect_table(task, fixed, column, args.bootstrap_reps)
        table.to_csv(args.task_dir / f"switch_effect_{column.split('_')[0]}.csv", index=False)
        parts.append(f"\n## {title}\n\n{markdown_table(table)}")
    text = "".join(parts)
    (args.task_dir / "switch_effect.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
