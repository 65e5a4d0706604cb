"""What both benchmark scripts print about the machine they ran on."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch


def usable_cores() -> set[int]:
    """The CPU cores this process may run on.

    :return: their indices
    """
    try:
        return os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return set(range(os.cpu_count() or 1))


def cpu_name() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (or what :mod:`platform` knows).

    :return: the name
    """
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def system_lines(with_load: bool = False) -> list[str]:
    """Markdown bullet lines: the CPU (optionally with its load average), torch, Python and the OS.

    :param with_load: add the load average, which tells how busy the machine was
    :return: the lines
    """
    cpu = f"- CPU: {cpu_name()} ({torch.backends.cpu.get_cpu_capability()}), {len(usable_cores())} usable cores"
    if with_load:
        try:
            cpu += ", load average " + ", ".join(f"{value:.2f}" for value in os.getloadavg())
        except OSError:
            pass
    return [cpu, f"- torch {torch.__version__}, Python {platform.python_version()}, {platform.system()} {platform.release()}"]
