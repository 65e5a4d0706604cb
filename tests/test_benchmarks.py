"""The benchmark scripts run end to end at tiny sizes and print their reports (no timing is checked)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def run_script(name: str, *args: str, cwd: Path) -> str:
    """Run one benchmark script in a fresh interpreter and return what it printed.

    :param name: the script's file name in ``benchmarks/``
    :param args: its command-line arguments
    :param cwd: the working directory
    :return: its standard output
    """
    completed = subprocess.run(
        [sys.executable, str(BENCHMARKS / name), *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )
    assert completed.returncode == 0, completed.stderr[-4000:]
    return completed.stdout


def test_step_time_reports_table_and_targets(tmp_path: Path) -> None:
    output = tmp_path / "step_time.md"
    args = ("--sizes", "sb3-64x64", "--rounds", "2", "--steps", "2", "--warmup", "1", "--output", str(output))
    printed = run_script("step_time.py", *args, cwd=tmp_path)
    report = output.read_text()
    assert "torch AMSGrad fused" in report and "DAmsGrad default" in report and "td-AmsGrad default, compiled=True" in report
    # the SB3-size target is checked, the 10M ones are reported as not run
    assert "DAmsGrad default <= 1.00x torch AMSGrad foreach at sb3-64x64" in printed
    assert "SKIP" in printed


def test_sac_throughput_reports_every_contender(tmp_path: Path) -> None:
    output = tmp_path / "sac.md"
    args = ("--rounds", "1", "--steps", "16", "--warmup", "24", "--learning-starts", "8", "--output", str(output))
    run_script("sac_throughput.py", *args, cwd=tmp_path)
    report = output.read_text()
    for contender in ("sb3-adam", "td-amsgrad", "td-amsgrad+callback", "sb3-adam+callback", "td-amsgrad+vmax-callback"):
        assert f"| {contender} |" in report
    assert "- td-amsgrad+vmax-callback vs td-amsgrad: " in report  # every checked target's per-round ratios


def test_td_breakdown_prints_every_part(tmp_path: Path) -> None:
    printed = run_script("td_breakdown.py", "--rounds", "1", "--steps", "1", cwd=tmp_path)
    for part in ("torch AMSGrad fused", "DAmsGrad default", "td-AmsGrad default", "td-AmsGrad reduction", "read g, m, v once"):
        assert part in printed


def test_a_verdict_says_when_its_rounds_cannot_tell_the_median_from_the_limit() -> None:
    sys.path.insert(0, str(BENCHMARKS))
    try:
        from verdict import median_ci, verdict
    finally:
        sys.path.remove(str(BENCHMARKS))
    clear = [0.90, 0.91, 0.92, 0.93, 0.94]
    line = verdict("x <= 1.00x y", clear, 1.0, at_most=True)
    low, high = median_ci(clear)
    assert 0.90 <= low <= 0.92 <= high <= 0.94  # medians of resamples of the five
    assert line == f"PASS x <= 1.00x y: 0.920x (95% CI of the median over 5 rounds {low:.3f}-{high:.3f})"
    # the median passes, but rounds this spread cannot tell it from the limit
    spread = [0.80, 0.95, 0.99, 1.10, 1.20]
    line = verdict("x <= 1.00x y", spread, 1.0, at_most=True)
    assert line.startswith("PASS x <= 1.00x y: 0.990x (") and line.endswith(
        "which holds the limit: within the noise of these rounds)"
    )
    assert verdict("fps >= 0.98x", spread, 0.98, at_most=False).startswith("PASS fps >= 0.98x: 0.990x")
    assert verdict("fps >= 1.00x", clear, 1.0, at_most=False).startswith("FAIL fps >= 1.00x: 0.920x")
    low, high = median_ci(spread)
    assert (low, high) == median_ci(spread) and 0.80 <= low <= 0.99 <= high <= 1.20
