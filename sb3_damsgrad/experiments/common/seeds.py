"""Seeds of the experiments: one meaning of ``--seeds`` in every command, and a run's random streams."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np

from sb3_damsgrad.experiments.common.arguments import non_negative_int, positive_int

__all__ = ["add_seed_options", "check_seeds", "seeds_from_args", "stream_seeds"]


def add_seed_options(parser: argparse.ArgumentParser, default: int) -> None:
    """The ``--seeds N`` and ``--first-seed S`` options: the ``N`` seeds ``S, S + 1, ..., S + N - 1``
    (read them with :func:`seeds_from_args`). ``--seeds 5`` is seeds 0 to 4 in every command.

    :param parser: the command's parser
    :param default: the default number of seeds
    """
    parser.add_argument(
        "--seeds",
        type=positive_int,
        default=default,
        metavar="N",
        help="how many seeds: one run per seed and variant, with seeds FIRST, FIRST+1, ..., FIRST+N-1 "
        "(--seeds 5: seeds 0 to 4)",
    )
    parser.add_argument("--first-seed", type=non_negative_int, default=0, metavar="FIRST", help="the first seed (see --seeds)")


def seeds_from_args(args: argparse.Namespace) -> list[int]:
    """The seeds that ``--seeds`` and ``--first-seed`` name (see :func:`add_seed_options`).

    :param args: the parsed options
    """
    return list(range(args.first_seed, args.first_seed + args.seeds))


def check_seeds(seeds: Sequence[int]) -> None:
    """Raise a ``ValueError`` if a seed is negative (numpy's seed sequences take none) or repeats (its
    runs would be the same run, counted twice).

    :param seeds: the seeds of an experiment
    """
    negative = [seed for seed in seeds if seed < 0]
    if negative:
        raise ValueError(f"seeds={list(seeds)} has negative {negative}: seeds must be >= 0")
    repeated = sorted({seed for seed in seeds if list(seeds).count(seed) > 1})
    if repeated:
        raise ValueError(f"seeds={list(seeds)} repeat {repeated}: each seed is one run per variant")


def stream_seeds(seed: int) -> tuple[int, int]:
    """The seeds of a run's two random streams, spawned from ``seed``: the model's and the data's.

    Seeding a model's initialization and its batch generator with ``seed`` itself would make both draw
    the same Mersenne Twister sequence, so that the first batch is a function of the initial weights.

    :param seed: the run's seed
    :return: ``(model_seed, data_seed)``, for ``torch.manual_seed`` and a ``torch.Generator``
    """
    model, data = np.random.SeedSequence(seed).spawn(2)
    return int(model.generate_state(1, np.uint64)[0]), int(data.generate_state(1, np.uint64)[0])
