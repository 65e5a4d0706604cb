"""examples/sbx_quickstart.py runs as a user would run it, with a few hundred steps, in an empty folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("jax")
pytest.importorskip("optax")
pytest.importorskip("sbx")

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sbx_quickstart.py"


def test_sbx_quickstart(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SB3_DAMSGRAD_EXAMPLE_STEPS": "300"}
    result = subprocess.run([sys.executable, str(EXAMPLE)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    for label in ("actor", "critic", "ent_coef"):
        assert f"|    {label}_replacement_rate" in result.stdout
    assert "saved to sbx_sac_td_amsgrad.zip and continued: 330 steps" in result.stdout
    assert (tmp_path / "sbx_sac_td_amsgrad.zip").is_file()
