"""Which optional extra a module needs, and the one-line error when it is missing."""

from __future__ import annotations

import importlib
import sys
from types import ModuleType

__all__ = ["MissingExtraError", "import_with_extra"]

#: the third-party modules each extra brings, as imported (module names, not distribution names)
EXTRAS: dict[str, tuple[str, ...]] = {
    "zoo": ("rl_zoo3", "pybullet_envs_gymnasium", "pybullet", "yaml", "optuna", "requests"),
    "experiments": ("pandas", "matplotlib", "rliable", "tensorboard", "tqdm", "rich", "scipy", "arch"),
    "distributed": ("dask", "distributed"),
}


class MissingExtraError(ImportError):
    """A module of this package needs an extra that is not installed.

    :param extra: the extra's name, as in ``pip install "sb3-damsgrad[EXTRA]"``
    :param missing: the module that could not be imported
    :param what: what needs it, for the message
    """

    def __init__(self, extra: str, missing: str, what: str) -> None:
        self.extra = extra
        super().__init__(f'{what} needs the [{extra}] extra ({missing} is missing): pip install "sb3-damsgrad[{extra}]"')


def extra_of(module: str) -> str | None:
    """The extra that brings a top-level module, or ``None`` if no extra does.

    :param module: a module name, e.g. ``"rliable.metrics"``
    """
    top = module.split(".")[0]
    for extra, modules in EXTRAS.items():
        if top in modules:
            return extra
    return None


def import_with_extra(name: str, what: str, default_extra: str = "experiments") -> ModuleType:
    """Import one of this package's modules, or raise :class:`MissingExtraError` naming the extra that a
    missing third-party module belongs to.

    :param name: the module to import, e.g. ``"sb3_damsgrad.experiments.rl"``
    :param what: what needs it, for the message (e.g. ``"sb3-damsgrad rl"``)
    :param default_extra: the extra to name for a missing module no extra lists
    """
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as error:
        missing = error.name or ""
        if missing.split(".")[0] == "sb3_damsgrad":
            raise
        raise MissingExtraError(extra_of(missing) or default_extra, missing, what) from error


def exit_missing_extra(error: MissingExtraError) -> None:
    """Print the error's one line to stderr and exit with status 2, as a usage error does.

    :param error: the error
    """
    print(f"error: {error}", file=sys.stderr)
    raise SystemExit(2)
