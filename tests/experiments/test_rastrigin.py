"""The ``rastrigin`` experiment: the CLI in a tiny configuration, and runs that reach the global minimum."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import pytest
import torch

from sb3_damsgrad import PRESETS
from sb3_damsgrad.experiments import rastrigin as rastrigin_module
from sb3_damsgrad.experiments.cli import main
from sb3_damsgrad.experiments.common.tables import markdown_table
from sb3_damsgrad.experiments.common.variants import display_name
from sb3_damsgrad.experiments.rastrigin import (
    START,
    TunedVariant,
    optimize,
    rastrigin,
    rastrigin_grad,
    report,
    results_table,
    tune,
)

COLUMNS = ["variant", "lr", "k_dof", "final_x1", "final_x2", "final_distance", "final_loss", "reached"]


def test_cli_writes_figure_table_and_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["rastrigin", "--output-dir", str(tmp_path), "--variants", "amsgrad", "td-amsgrad"]
    assert main([*args, "--trials", "3", "--steps", "200", "--seed", "1", "--no-progress"]) == 0
    table = pd.read_csv(tmp_path / "rastrigin.csv", float_precision="round_trip")
    assert table["variant"].tolist() == ["amsgrad", "td-amsgrad"]
    assert set(COLUMNS) <= set(table.columns)
    assert table["trials"].eq(3).all() and table["steps"].eq(200).all()
    assert table["lr"].between(1e-3, 10.0).all()
    amsgrad, td_amsgrad = table.itertuples(index=False)
    assert math.isinf(amsgrad.k_dof) and 0.1 <= td_amsgrad.k_dof <= 100.0  # only t-variants tune k_dof
    for row in (amsgrad, td_amsgrad):
        # the reported point is where the best trial's hyperparameters end, again
        end = optimize(row.variant, row.lr, None if math.isinf(row.k_dof) else row.k_dof, steps=200)[-1]
        assert (row.final_x1, row.final_x2) == tuple(end.tolist())
        assert row.final_distance == pytest.approx(math.hypot(row.final_x1, row.final_x2))
        assert row.final_loss == pytest.approx(float(rastrigin(end)))

    assert (tmp_path / "rastrigin.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (tmp_path / "rastrigin.md").read_text()
    assert "| AMSGrad |" in report and "| td-AmsGrad |" in report
    out = capsys.readouterr().out
    assert out.count("final distance to (0, 0)") == 2
    assert f"{amsgrad.final_distance:.3g}" in out


@pytest.mark.parametrize(
    "variant, lr, k_dof, steps",
    [
        # inside the central basin from step ~200 on, 1e-12 away at step 500, for every lr in about [0.875, 0.882]
        ("amsgrad", 0.8776, None, 500),
        ("d-amsgrad", 0.8776, None, 500),
        # td-AmsGrad has no such window (its paths are chaotic at these lr), so no point of it is pinned here
    ],
)
def test_reaches_the_global_minimum(variant: str, lr: float, k_dof: float | None, steps: int) -> None:
    trajectory = optimize(variant, lr, k_dof, steps)
    assert float(torch.linalg.vector_norm(trajectory[-1])) < 1e-3


def test_amsgrad_leaves_the_minimum_again_later() -> None:
    # with v_max fixed, the bias correction sqrt(1 - beta2^t) keeps raising the step until the minimum
    # turns unstable (lr_eff * L'' passes 2 (1 + beta1) / (1 - beta1)): 1e-16 at step 700, 1e-3 by 1000
    distances = torch.linalg.vector_norm(optimize("amsgrad", 0.8776, None, 1000), dim=1)
    assert distances[700] < 1e-12 and distances[1000] > 1e-3


def test_optimize_trajectory() -> None:
    trajectory = optimize("td-amsgrad", 0.5, 2.0, steps=50)
    assert trajectory.shape == (51, 2) and trajectory.dtype == torch.float64
    assert trajectory[0].tolist() == list(START)
    assert torch.equal(trajectory, optimize("td-amsgrad", 0.5, 2.0, steps=50))  # deterministic
    assert not torch.equal(trajectory, optimize("td-amsgrad", 0.5, 20.0, steps=50))  # k_dof is used
    # a tiny lr cannot leave the local minimum next to the start
    assert torch.linalg.vector_norm(optimize("adam", 1e-3, None, 200)[-1] - torch.tensor(START)) < 0.1


def test_rastrigin_and_its_gradient() -> None:
    assert float(rastrigin(torch.zeros(2, dtype=torch.float64))) == 0.0
    assert float(rastrigin(torch.tensor(START, dtype=torch.float64))) == pytest.approx(34.0)
    points = torch.randn(20, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 3
    points.requires_grad_(True)
    rastrigin(points).sum().backward()
    assert torch.allclose(rastrigin_grad(points.detach()), points.grad)


def test_display_name_and_markdown_table() -> None:
    assert [display_name(name) for name in PRESETS] == ["Adam", "AMSGrad", "d-AmsGrad", "t-Adam", "t-AmsGrad", "td-AmsGrad"]
    assert display_name("td-amsgrad(beta3=0.999)") == "td-AmsGrad(beta3=0.999)"
    table = markdown_table(pd.DataFrame({"a": [1.23456, 2.0], "b": ["x", "y"]}))
    assert table == "| a | b |\n|---|---|\n| 1.235 | x |\n| 2 | y |\n"


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--trials", "0"], "argument --trials: 0 must be >= 1"),
        (["--steps", "-1"], "argument --steps: -1 must be >= 1"),
        (["--lr-range", "5", "1"], "--lr-range 5 1 must satisfy 0 < LOW <= HIGH < inf"),
        (["--k-dof-range", "0", "10"], "--k-dof-range 0 10 must satisfy 0 < LOW <= HIGH < inf"),
        (["--lr-range", "1", "inf"], "--lr-range 1 inf must satisfy 0 < LOW <= HIGH < inf"),
        (["--k-dof-range", "1", "inf"], "--k-dof-range 1 inf must satisfy 0 < LOW <= HIGH < inf"),
        (["--seed", "-1"], "argument --seed: -1 must be >= 0"),  # Optuna's sampler takes none
    ],
)
def test_bad_options_are_usage_errors(
    options: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        status = main(["rastrigin", *options, "--output-dir", str(tmp_path / "out")])
    except SystemExit as exit_:  # argparse's own usage errors
        status = exit_.code
    assert status == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_reached_is_of_the_final_point_and_closest_of_the_whole_path() -> None:
    """A path through (0, 0) that ends at (1, 0): it came within 0 of the minimum at step 1 but did
    not reach it (``reached`` is about where the run ends)."""
    path = torch.tensor([[2.0, 0.0], [0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    result = TunedVariant("amsgrad", lr=0.1, k_dof=math.inf, trajectory=path, n_trials=1, n_reached=0)
    assert result.closest == (0.0, 1)
    row = results_table([result], steps=2).iloc[0]
    assert (row["final_x1"], row["final_x2"], row["final_distance"]) == (1.0, 0.0, 1.0)
    assert not row["reached"] and (row["closest_distance"], row["closest_step"]) == (0.0, 1)


def test_trials_reached_counts_the_trials_that_ended_within_1e_3(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two trials end 5e-3 and 1e-4 from (0, 0): one of the two reached it (within 1e-3), the best one."""
    ends = iter([5e-3, 1e-4, 1e-4])  # the two trials, then the best trial's trajectory again

    def fake_optimize(variant: str, lr: float, k_dof: float | None, steps: int) -> torch.Tensor:
        return torch.tensor([list(START), [next(ends), 0.0]], dtype=torch.float64)

    monkeypatch.setattr(rastrigin_module, "optimize", fake_optimize)
    result = tune("amsgrad", n_trials=2, steps=1)
    assert (result.n_trials, result.n_reached, result.final_distance) == (2, 1, 1e-4)
    table = results_table([result], steps=1)
    assert table["reached"].tolist() == [True] and table["trials_reached"].tolist() == [1]
    text = report(table, 2, 1, 0, (1e-3, 10.0), (0.1, 100.0))
    assert text.splitlines()[-1].endswith("| yes | 0.0001 | 1 | 1/2 |")
