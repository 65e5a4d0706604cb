"""The ``sb3-damsgrad`` command (also ``python -m sb3_damsgrad``): the paper's experiments and the RL benchmark.

::

    sb3-damsgrad rastrigin --output-dir runs/rastrigin
    sb3-damsgrad nonstationary --beta3 0.9992 0.9995

Each experiment module keeps its own command-line wiring, an ``add_arguments(parser)`` and a
``main(args) -> int``; this module only lists them in :data:`SUBCOMMANDS`, and imports the one that
runs, so that ``sb3-damsgrad --help`` imports none of them (nor torch). A new experiment is one more
:class:`Subcommand` entry.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from sb3_damsgrad._version import __version__
from sb3_damsgrad.extras import MissingExtraError, exit_missing_extra, import_with_extra

__all__ = ["SUBCOMMANDS", "Subcommand", "build_parser", "main"]


@dataclass(frozen=True)
class Subcommand:
    """One subcommand of ``sb3-damsgrad``.

    :param name: the subcommand's name on the command line
    :param help: one line for ``sb3-damsgrad --help``
    :param module: the module with its ``add_arguments(parser)`` and ``main(args) -> int``
    """

    name: str
    help: str
    module: str


SUBCOMMANDS: list[Subcommand] = [
    Subcommand(
        "rastrigin",
        "tune each optimizer on the 2-D Rastrigin function from (-3, 5) and plot the trajectories (paper Fig. 2)",
        "sb3_damsgrad.experiments.rastrigin",
    ),
    Subcommand(
        "nonstationary",
        "regression whose target scale jumps during training: loss and v_max replacement rate per optimizer",
        "sb3_damsgrad.experiments.nonstationary",
    ),
    Subcommand(
        "latent",
        "learn the latent dynamics of CPG hexapod walking (q-VAE, paper Fig. 4): 1-step and T-step prediction errors",
        "sb3_damsgrad.experiments.latent",
    ),
    Subcommand(
        "rl",
        "benchmark optimizer variants on SB3 agents with the RL Zoo: learning curves, IQM/mean CIs, P(improvement)",
        "sb3_damsgrad.experiments.rl",
    ),
]


def _chosen(argv: Sequence[str], subcommands: Sequence[Subcommand]) -> Subcommand | None:
    """The subcommand named first on the command line, if any."""
    names = {subcommand.name: subcommand for subcommand in subcommands}
    for arg in argv:
        if not arg.startswith("-"):
            return names.get(arg)
    return None


def build_parser(
    subcommands: Sequence[Subcommand] = SUBCOMMANDS, argv: Sequence[str] | None = None
) -> argparse.ArgumentParser:
    """The argument parser with one subparser per subcommand; only the subcommand that ``argv``
    names gets its options (its module is imported for them), unless ``argv`` is ``None``, where all do.

    :param subcommands: the subcommands to offer
    :param argv: the command line to be parsed
    """
    parser = argparse.ArgumentParser(prog="sb3-damsgrad", description="Experiments of the d-AmsGrad paper (Kobayashi).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(title="experiments", dest="command", metavar="COMMAND", required=True)
    chosen = None if argv is None else _chosen(argv, subcommands)
    for subcommand in subcommands:
        subparser = subparsers.add_parser(
            subcommand.name,
            help=subcommand.help,
            description=subcommand.help,
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        if argv is None or subcommand is chosen:
            module = import_with_extra(subcommand.module, f"sb3-damsgrad {subcommand.name}")
            module.add_arguments(subparser)
            subparser.set_defaults(run=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and run the chosen subcommand.

    :param argv: the arguments after the program name; ``None`` reads ``sys.argv``
    :return: the exit status
    """
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser(argv=argv).parse_args(argv)
    except MissingExtraError as error:
        exit_missing_extra(error)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
