"""The ``sb3-damsgrad`` command (also ``python -m sb3_damsgrad``): the paper's experiments.

::

    sb3-damsgrad rastrigin --output-dir docs/results/rastrigin
    sb3-damsgrad nonstationary --output-dir docs/results/nonstationary --beta3 0.9992 0.9995

Each experiment module keeps its own command-line wiring, an ``add_arguments(parser)`` and a
``main(args) -> int``; this module only lists them in :data:`SUBCOMMANDS`. A new experiment is one
more :class:`Subcommand` entry.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from sb3_damsgrad import __version__, latent, nonstationary, rastrigin, rl

__all__ = ["SUBCOMMANDS", "Subcommand", "build_parser", "main"]


@dataclass(frozen=True)
class Subcommand:
    """One subcommand of ``sb3-damsgrad``.

    :param name: the subcommand's name on the command line
    :param help: one line for ``sb3-damsgrad --help``
    :param add_arguments: adds the subcommand's options to its parser
    :param run: runs the subcommand on the parsed options and returns the exit status
    """

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


SUBCOMMANDS: list[Subcommand] = [
    Subcommand(
        "rastrigin",
        "tune each optimizer on the 2-D Rastrigin function from (-3, 5) and plot the trajectories (paper Fig. 2)",
        rastrigin.add_arguments,
        rastrigin.main,
    ),
    Subcommand(
        "nonstationary",
        "regression whose target scale jumps during training: loss and v_max replacement rate per optimizer",
        nonstationary.add_arguments,
        nonstationary.main,
    ),
    Subcommand(
        "latent",
        "learn the latent dynamics of CPG hexapod walking (q-VAE, paper Fig. 4): 1-step and T-step prediction errors",
        latent.add_arguments,
        latent.main,
    ),
    Subcommand(
        "rl",
        "benchmark optimizer variants on SB3 agents with the RL Zoo: learning curves, IQM/mean CIs, P(improvement)",
        rl.add_arguments,
        rl.main,
    ),
]


def build_parser(subcommands: Sequence[Subcommand] = SUBCOMMANDS) -> argparse.ArgumentParser:
    """The argument parser with one subparser per subcommand.

    :param subcommands: the subcommands to offer
    """
    parser = argparse.ArgumentParser(prog="sb3-damsgrad", description="Experiments of the d-AmsGrad paper (Kobayashi).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(title="experiments", dest="command", metavar="COMMAND", required=True)
    for subcommand in subcommands:
        subparser = subparsers.add_parser(
            subcommand.name,
            help=subcommand.help,
            description=subcommand.help,
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        subcommand.add_arguments(subparser)
        subparser.set_defaults(run=subcommand.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and run the chosen subcommand.

    :param argv: the arguments after the program name; ``None`` reads ``sys.argv``
    :return: the exit status
    """
    args = build_parser().parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
