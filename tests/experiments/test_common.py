"""What the experiments share: one meaning of --seeds, the output folder and its overwrite guard,
the markdown tables, the provenance line."""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd
import pytest

from sb3_damsgrad.experiments.cli import build_parser, main

COMMANDS = ("rastrigin", "nonstationary", "latent", "rl")
RESULTS = Path(__file__).parents[2] / "docs" / "results"


@pytest.mark.parametrize("command", ["nonstationary", "latent", "rl"])
def test_seeds_is_a_count_in_every_command(command: str) -> None:
    from sb3_damsgrad.experiments.common.seeds import seeds_from_args

    args = build_parser(argv=[command]).parse_args([command, "--seeds", "5"])
    assert seeds_from_args(args) == [0, 1, 2, 3, 4]
    args = build_parser(argv=[command]).parse_args([command, "--seeds", "2", "--first-seed", "7"])
    assert seeds_from_args(args) == [7, 8]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_no_progress_overwrite_and_a_new_default_folder(command: str) -> None:
    args = build_parser(argv=[command]).parse_args([command, "--no-progress", "--overwrite"])
    assert args.no_progress and args.overwrite and args.output_dir is None


def test_the_default_folder_is_new_and_said(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sb3_damsgrad.experiments.common.output import resolve_output_dir

    monkeypatch.chdir(tmp_path)
    args = argparse.Namespace(output_dir=None, overwrite=False)
    first = resolve_output_dir(args, "rl", ("report.md",))
    first.mkdir(parents=True)
    second = resolve_output_dir(args, "rl", ("report.md",))
    assert first != second and first.parent == second.parent == Path("runs") and first.name.startswith("rl-")
    assert not second.exists() and str(first) in capsys.readouterr().out


def test_a_folder_of_results_needs_overwrite(tmp_path: Path) -> None:
    from sb3_damsgrad.experiments.common.output import resolve_output_dir

    (tmp_path / "report.md").write_text("# results\n")
    with pytest.raises(ValueError, match=r"holds results already \(report.md\): give --overwrite"):
        resolve_output_dir(argparse.Namespace(output_dir=tmp_path, overwrite=False), "rl", ("report.md",))
    assert resolve_output_dir(argparse.Namespace(output_dir=tmp_path, overwrite=True), "rl", ("report.md",)) == tmp_path
    # --report-only rewrites the report of the folder it names, and needs one named
    assert resolve_output_dir(argparse.Namespace(output_dir=tmp_path, overwrite=False), "rl", ("report.md",), True) == tmp_path
    with pytest.raises(ValueError, match="name their folder with --output-dir"):
        resolve_output_dir(argparse.Namespace(output_dir=None, overwrite=False), "rl", ("report.md",), True)


@pytest.mark.parametrize(
    ("command", "options", "result"),
    [
        ("rastrigin", ["--trials", "1", "--steps", "5", "--variants", "adam"], "rastrigin.md"),
        ("nonstationary", ["--steps", "5", "--log-every", "5", "--variants", "adam", "--beta3", "--seeds", "1"],
         "nonstationary.md"),
        ("latent", ["--updates", "2", "--log-every", "1", "--eval-every", "2", "--variants", "t-adam", "--beta3",
                    "--seeds", "1", "--hidden", "4", "--layers", "1", "--train-trajectories", "2",
                    "--test-trajectories", "1", "--length", "12", "--horizon", "2", "--bootstrap-reps", "10"], "latent.md"),
    ],
)  # fmt: skip
def test_the_committed_results_are_not_overwritten(
    command: str, options: list[str], result: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / command
    folder.mkdir()
    (folder / result).write_text("committed\n")
    assert main([command, *options, "--no-progress", "--output-dir", str(folder)]) == 2
    assert "give --overwrite" in capsys.readouterr().err and (folder / result).read_text() == "committed\n"
    assert main([command, *options, "--no-progress", "--output-dir", str(folder), "--overwrite"]) == 0
    assert (folder / result).read_text() != "committed\n"


def test_rl_refuses_a_folder_of_results_before_any_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "rl"
    folder.mkdir()
    (folder / "report.md").write_text("committed\n")
    assert main(["rl", "--steps", "100", "--eval-freq", "100", "--output-dir", str(folder)]) == 2
    assert "give --overwrite" in capsys.readouterr().err and sorted(p.name for p in folder.iterdir()) == ["report.md"]


def test_one_markdown_writer_gives_the_committed_tables() -> None:
    from sb3_damsgrad.experiments.common.tables import markdown_table

    report = (RESULTS / "rl-sac" / "report.md").read_text()
    for name in ("scores.csv", "probability_of_improvement.csv"):
        table = pd.read_csv(RESULTS / "rl-sac" / name, float_precision="round_trip")
        assert markdown_table(table, "{:.6g}") in report, name
    rastrigin = pd.read_csv(RESULTS / "rastrigin" / "rastrigin.csv", float_precision="round_trip")
    assert "| variant | lr | k_dof |" in markdown_table(rastrigin)
    frame = pd.DataFrame({"a": [1.23456, float("nan")], "b": ["x", None], "c": [float("inf"), -float("inf")]})
    assert markdown_table(frame) == "| a | b | c |\n|---|---|---|\n| 1.235 | x | inf |\n|  |  | -inf |\n"
    assert markdown_table(frame.iloc[:0]) == "(no rows)\n"


def test_the_committed_latent_tables_come_from_its_summary() -> None:
    from sb3_damsgrad.experiments.common.tables import markdown_table
    from sb3_damsgrad.experiments.latent.report import error_table

    summary = pd.read_csv(RESULTS / "latent" / "summary.csv", float_precision="round_trip")
    assert markdown_table(error_table(summary)) in (RESULTS / "latent" / "latent.md").read_text()


def test_the_provenance_line_names_the_packages_python_and_the_machine() -> None:
    import os
    import platform

    from sb3_damsgrad.experiments.common.provenance import stamp

    line = stamp(("torch", "sb3-damsgrad"))
    assert line.startswith("torch ") and f"Python {platform.python_version()}; " in line
    assert line.endswith(f"{platform.machine()} CPU, {os.cpu_count()} cores")


def test_latent_imports_no_other_experiment() -> None:
    import ast

    folder = Path(__file__).parents[2] / "sb3_damsgrad" / "experiments" / "latent"
    for path in folder.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                for other in ("nonstationary", "rastrigin", "rl"):
                    assert not node.module.startswith(f"sb3_damsgrad.experiments.{other}"), (path.name, node.module)
