"""Where a command writes: a new folder by default, and an existing results folder only when told.

Without ``--output-dir`` a command writes to a new folder, ``runs/<command>-<date>-<time>`` under the
current directory, and says so before it starts. A folder named with ``--output-dir`` that already
holds the command's results (its report, or one of its tables) is refused unless ``--overwrite`` is
given, so that running a command in the clone leaves the committed ``docs/results`` as they are. A
folder without them (new, empty, or a grid of ``sb3-damsgrad rl`` that has not finished) is written
to as it is: naming the folder of an unfinished grid resumes it.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["RUNS_FOLDER", "add_output_options", "resolve_output_dir"]

#: the folder under which a command without ``--output-dir`` makes its own
RUNS_FOLDER = Path("runs")


def add_output_options(parser: argparse.ArgumentParser, command: str) -> None:
    """The ``--output-dir`` and ``--overwrite`` options (read them with :func:`resolve_output_dir`).

    :param parser: the command's parser
    :param command: the command's name, for the help text
    """
    parser.add_argument(
        "--output-dir",
        type=Path,
        default=None,
        help=f"folder for the outputs (none: a new folder {RUNS_FOLDER}/{command}-DATE-TIME); a folder that "
        "holds results already needs --overwrite",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="write into an --output-dir that holds results already, replacing them"
    )


def _new_folder(command: str) -> Path:
    base = RUNS_FOLDER / f"{command}-{time.strftime('%Y%m%d-%H%M%S')}"
    path, count = base, 1
    while path.exists():
        count += 1
        path = base.with_name(f"{base.name}-{count}")
    return path


def resolve_output_dir(args: argparse.Namespace, command: str, results: Sequence[str], rewrite: bool = False) -> Path:
    """The folder a command writes to, refused where it holds results and ``--overwrite`` is not given.

    :param args: the parsed options, with ``output_dir`` and ``overwrite``
    :param command: the command's name, for the default folder
    :param results: the files whose presence makes a folder one of results, e.g. ``("report.md",)``
    :param rewrite: the command rewrites the report of existing results (``--report-only``): it needs
        the folder named, and no ``--overwrite``
    :raises ValueError: naming the folder and the option
    """
    if args.output_dir is None:
        if rewrite:
            raise ValueError("--report-only rewrites the report of earlier results: name their folder with --output-dir")
        folder = _new_folder(command)
        print(f"writing to {folder} (a new folder: name it with --output-dir to resume or rewrite it)")
        return folder
    folder = Path(args.output_dir)
    held = [name for name in results if (folder / name).exists()]
    if held and not (args.overwrite or rewrite):
        raise ValueError(
            f"--output-dir {folder} holds results already ({', '.join(held)}): give --overwrite to replace them, "
            "or another --output-dir"
        )
    return folder
