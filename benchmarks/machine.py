"""What the benchmark scripts print about the machine, the code and the command they ran."""

from __future__ import annotations

import hashlib
import os
import platform
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

#: the modules of ``sb3_damsgrad`` the benchmarks run (their hash goes into the reports)
MEASURED_MODULES = (
    "optim/damsgrad.py",
    "optim/functional.py",
    "optim/t_momentum.py",
    "optim/compiled_step.py",
    "optim/generated.py",
    "optim/workspace.py",
    "optim/fused_kernels.py",
    "optim/presets.py",
    "sb3/callbacks.py",
    "sb3/swap.py",
)
#: the modules of ``sb3_damsgrad`` the JAX benchmarks run
MEASURED_JAX_MODULES = ("optax/transform.py", "optax/alias.py", "optax/agents.py", "optax/replacements.py")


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


def source_fingerprint(modules: Sequence[str] = MEASURED_MODULES) -> str:
    """A short hash of the measured ``sb3_damsgrad`` modules, to tell which code state a report measured.

    :param modules: their paths inside the package
    :return: 12 hexadecimal digits
    """
    import sb3_damsgrad  # here: the scripts put a checkout on sys.path first where the package is not installed

    digest = hashlib.sha256()
    package = Path(sb3_damsgrad.__file__).parent
    for name in modules:
        path = package / name
        digest.update(name.encode())
        digest.update(path.read_bytes() if path.exists() else b"")
    return digest.hexdigest()[:12]


def code_line(modules: Sequence[str] = MEASURED_MODULES) -> str:
    """A markdown bullet line: the package version and the hash of the measured modules.

    :param modules: their paths inside the package
    :return: the line
    """
    import sb3_damsgrad

    return f"- sb3-damsgrad {sb3_damsgrad.__version__} (sha256 of {', '.join(modules)}: {source_fingerprint(modules)})"


def command_line(argv: Sequence[str] | None) -> str:
    """The command that ran the script, as a shell takes it.

    :param argv: the arguments the script's ``main`` was given (``None``: ``sys.argv[1:]``)
    :return: e.g. ``python benchmarks/step_time.py --rounds 9``
    """
    return "python " + shlex.join([sys.argv[0], *(sys.argv[1:] if argv is None else argv)])
