"""argparse ``type`` functions shared by the ``sb3-damsgrad`` subcommands: a bad value is a usage
error naming the option (exit status 2) before any run starts, not a traceback after training."""

from __future__ import annotations

import argparse

__all__ = ["positive_int", "zoo_hyperparameter"]


def positive_int(text: str) -> int:
    """An integer >= 1.

    :param text: the value given on the command line
    """
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def zoo_hyperparameter(text: str) -> str:
    """An rl_zoo3 ``--hyperparams`` entry, ``name:value``, whose value is a Python expression (rl_zoo3
    evaluates it); returned unchanged.

    :param text: the value given on the command line
    """
    name, colon, value = text.partition(":")
    if not colon or not name or not value:
        raise argparse.ArgumentTypeError(f"{text!r} is not name:value (e.g. learning_starts:1000)")
    try:
        compile(value, "<hyperparams>", "eval")
    except SyntaxError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a Python expression") from None
    return text
