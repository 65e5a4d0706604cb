"""What a report states about the software and the machine that produced its results."""

from __future__ import annotations

import os
import platform
from collections.abc import Sequence
from importlib.metadata import version

__all__ = ["machine", "stamp", "versions"]


def versions(packages: Sequence[str]) -> str:
    """The installed version of each distribution, then Python's: ``"torch 2.13.0, ..., Python 3.11.7"``.

    :param packages: distribution names, e.g. ``("torch", "rliable", "sb3-damsgrad")``
    """
    return ", ".join([*(f"{name} {version(name)}" for name in packages), f"Python {platform.python_version()}"])


def machine() -> str:
    """The processor architecture and the number of cores: ``"x86_64 CPU, 2 cores"``."""
    return f"{platform.machine()} CPU, {os.cpu_count()} cores"


def stamp(packages: Sequence[str]) -> str:
    """:func:`versions` and :func:`machine` in one line, as the reports state them.

    :param packages: distribution names
    """
    return f"{versions(packages)}; {machine()}"
