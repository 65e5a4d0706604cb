"""The switch effect: a variant's gain over torch-adam on the task minus its gain on the fixed twin, by seed."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

pytest.importorskip("rliable")

from sb3_damsgrad.experiments.switch_effect import main, switch_effect_table


def scores(returns: dict[str, list[list[float]]]) -> pd.DataFrame:
    """phase_scores rows: returns[variant][seed] = that run's train return in phases 0 and 1; 'all' their mean."""
    rows = []
    for variant, runs in returns.items():
        for seed, phases in enumerate(runs):
            for phase, value in [*enumerate(phases), ("all", sum(phases) / len(phases))]:
                rows.append({"algo": "sac", "env": "E", "variant": variant, "seed": seed, "phase": str(phase),
                             "train_return": value, "eval_return": value + 1.0})  # fmt: skip
    return pd.DataFrame(rows)


TASK = scores({"torch-adam": [[0.0, 10.0], [5.0, 20.0]], "d-amsgrad": [[1.0, 40.0], [6.0, 60.0]]})
FIXED = scores({"torch-adam": [[0.0, 50.0], [5.0, 50.0]], "d-amsgrad": [[1.0, 52.0], [6.0, 54.0]], "amsgrad": [[0.0, 0.0]]})


def test_the_switch_effect_is_the_gain_on_the_task_minus_the_gain_on_the_fixed_task_by_seed() -> None:
    table = switch_effect_table(TASK, FIXED, reps=200).set_index("phase")
    assert list(table["variant"]) == ["d-amsgrad"] * 3  # amsgrad ran on the fixed task only
    # phase 0 is the same task on both: gains 1 and 1, no effect
    assert table.loc["0", ["task_gain", "fixed_gain", "switch_effect", "ci_low", "ci_high"]].tolist() == [1, 1, 0, 0, 0]
    # phase 1: gains 30 and 40 on the task, 2 and 4 on the fixed task: effects 28 and 36
    assert table.loc["1", ["task_gain", "fixed_gain", "switch_effect"]].tolist() == [35, 3, 32]
    assert 28 <= table.loc["1", "ci_low"] <= table.loc["1", "ci_high"] <= 36
    assert table.loc["1", "higher_on_seeds"] == "2/2"
    assert table.loc["all", "switch_effect"] == pytest.approx(16)


def test_the_evaluations_come_from_their_own_column() -> None:
    table = switch_effect_table(TASK, FIXED, column="eval_return", reps=200).set_index("phase")
    assert table.loc["1", "switch_effect"] == 32  # the same offsets cancel


def test_grids_with_nothing_in_common_are_refused() -> None:
    with pytest.raises(ValueError, match="torch-adam"):
        switch_effect_table(TASK, scores({"d-amsgrad": [[0.0, 0.0]]}))
    with pytest.raises(ValueError, match="common seed"):
        switch_effect_table(TASK, scores({"torch-adam": [[0.0, 0.0]] * 3, "d-amsgrad": [[0.0, 0.0]] * 3}).query("seed == 2"))


def schedules(switches: str, steps: int = 40_000) -> pd.DataFrame:
    """phase_schedules rows of one run per seed of each variant, every run with the same switches."""
    return pd.DataFrame([{"algo": "sac", "env": "E", "variant": v, "seed": s, "switches": switches, "steps": steps}
                         for v in ("torch-adam", "d-amsgrad") for s in (0, 1)])  # fmt: skip


def write_grids(tmp_path: Path, fixed_switches: str = "[20000]", fixed_steps: int = 40_000) -> tuple[Path, Path]:
    task, fixed = tmp_path / "task", tmp_path / "fixed"
    for folder, frame, plan in ((task, TASK, schedules("[20000]")), (fixed, FIXED, schedules(fixed_switches, fixed_steps))):
        folder.mkdir()
        frame.to_csv(folder / "phase_scores.csv", index=False)
        plan.to_csv(folder / "phase_schedules.csv", index=False)
    return task, fixed


@pytest.mark.parametrize(("switches", "steps"), [("[10000]", 40_000), ("[20000]", 80_000)])
def test_a_fixed_twin_on_other_phases_is_refused(tmp_path: Path, switches: str, steps: int) -> None:
    task, fixed = write_grids(tmp_path, switches, steps)
    with pytest.raises(ValueError, match=r"sac: the task's runs switch after steps .* must run the task's phases"):
        main([str(task), str(fixed)])
    assert not (task / "switch_effect.md").exists()


def test_the_command_writes_the_tables_into_the_task_folder(tmp_path: Path) -> None:
    task, fixed = write_grids(tmp_path)
    assert main([str(task), str(fixed), "--bootstrap-reps", "100"]) == 0
    assert pd.read_csv(task / "switch_effect_train.csv")["switch_effect"].tolist() == pytest.approx([0, 32, 16])
    assert "## Evaluations" in (task / "switch_effect.md").read_text()
    with pytest.raises(ValueError, match=r"no phase_scores\.csv"):
        main([str(task), str(tmp_path / "missing")])
