"""argparse ``type`` functions shared by the ``sb3-damsgrad`` subcommands: a bad value is a usage
error naming the option (exit status 2) before any run starts, not a traceback after training."""

from __future__ import annotations

import argparse

__all__ = ["non_negative_int", "positive_int", "zoo_hyperparameter"]

#: the rl_zoo3 hyperparameters the optimizer variants write, with what they hold
VARIANT_KEYS = {
    "policy_kwargs": "its optimizer_class and optimizer_kwargs",
    "callback": "the replacement-rate and optimizer-swap callbacks",
}


def _int_at_least(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"{value} must be >= {least}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1.

    :param text: the value given on the command line
    """
    return _int_at_least(text, 1)


def non_negative_int(text: str) -> int:
    """An integer >= 0, such as a seed (numpy and Optuna take no negative one).

    :param text: the value given on the command line
    """
    return _int_at_least(text, 0)


def zoo_hyperparameter(text: str) -> str:
    """An rl_zoo3 ``--hyperparams`` entry, ``name:value``, whose value is a Python expression (rl_zoo3
    evaluates it) and whose name is not one the variants set (:data:`VARIANT_KEYS`); returned unchanged.

    :param text: the value given on the command line
    """
    name, colon, value = text.partition(":")
    if not colon or not name or not value:
        raise argparse.ArgumentTypeError(f"{text!r} is not name:value (e.g. learning_starts:1000)")
    if name in VARIANT_KEYS:
        # rl_zoo3 replaces the whole entry, and with it each variant's optimizer or callbacks
        holds = VARIANT_KEYS[name]
        raise argparse.ArgumentTypeError(f"{name!r} cannot be overridden: it holds what each variant sets ({holds})")
    try:
        compile(value, "<hyperparams>", "eval")
    except SyntaxError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a Python expression") from None
    from rl_zoo3 import utils

    try:
        eval(value, vars(utils).copy())  # where rl_zoo3's StoreDict evaluates it: a bare word fails there
    except Exception as error:  # whatever the expression raises: rl_zoo3 would raise it in every run
        raise argparse.ArgumentTypeError(
            f"{text!r}: rl_zoo3 cannot evaluate {value!r} ({type(error).__name__}: {error}); quote a string, "
            "e.g. learning_rate:'lin_7e-4'"
        ) from None
    return text
