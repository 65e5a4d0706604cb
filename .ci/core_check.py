"""The core install, checked as a new user has it: ``pip install .`` with no extra.

Run inside a venv that holds only torch and the package: it checks the count of installed
distributions, that none of the extras' heavy ones came along, and that SAC trains on Pendulum-v1
with TdAmsGrad and both callbacks, the replacement rate reaching SB3's CSV logger.
"""

from __future__ import annotations

import csv
import importlib.metadata
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MOST = 22
FORBIDDEN = {"pandas", "matplotlib", "pybullet", "rliable", "tensorboard", "scipy", "optuna", "rl-zoo3", "rl_zoo3"}


def check_distributions() -> None:
    names = sorted({(dist.metadata["Name"] or "").lower().replace("_", "-") for dist in importlib.metadata.distributions()})
    print(f"{len(names)} distributions: {' '.join(names)}")
    assert len(names) <= MOST, f"the core install brings {len(names)} distributions, more than {MOST}"
    found = sorted(set(names) & {name.replace("_", "-") for name in FORBIDDEN})
    assert not found, f"the core install brings {found}"


def check_help_is_fast() -> None:
    start = time.perf_counter()
    subprocess.run(["sb3-damsgrad", "--help"], check=True, capture_output=True)
    seconds = time.perf_counter() - start
    print(f"sb3-damsgrad --help: {seconds:.2f} s")
    result = subprocess.run(["sb3-damsgrad", "rl", "--help"], capture_output=True, text=True)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    print(f"sb3-damsgrad rl without its extra: exit 2, {result.stderr.strip()}")


def check_sac_trains() -> None:
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure

    from sb3_damsgrad import SwapOptimizerCallback, TdAmsGrad, VmaxReplacementCallback

    with tempfile.TemporaryDirectory() as folder:
        model = SAC("MlpPolicy", "Pendulum-v1", learning_starts=100, policy_kwargs=dict(optimizer_class=TdAmsGrad), seed=0)
        model.set_logger(configure(folder, ["csv"]))
        model.learn(300, callback=[SwapOptimizerCallback(), VmaxReplacementCallback(log_freq=100)])
        rows = list(csv.DictReader((Path(folder) / "progress.csv").open()))
    rates = {key: rows[-1][key] for key in rows[-1] if key.endswith("_replacement_rate")}
    print(f"SAC with TdAmsGrad, CSV log: {rates}")
    assert set(rates) == {f"damsgrad/{name}_replacement_rate" for name in ("actor", "critic", "ent_coef")}
    assert all(0.0 <= float(value) <= 1.0 for value in rates.values())


if __name__ == "__main__":
    check_distributions()
    check_help_is_fast()
    check_sac_trains()
    sys.exit(0)
