"""The benchmark scripts run end to end at tiny sizes and print their reports (no timing is checked)."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def benchmark_module(name: str) -> ModuleType:
    """Import a module of ``benchmarks/`` (which imports its neighbours as top-level modules)."""
    sys.path.insert(0, str(BENCHMARKS))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(BENCHMARKS))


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
    # the SB3-size targets are checked, the 10M ones are reported as not run
    assert "DAmsGrad default <= 1.00x torch AMSGrad foreach at sb3-64x64" in printed
    assert "DAmsGrad default <= 1.05x torch AMSGrad fused at sb3-64x64: " in printed
    assert "td-AmsGrad default, compiled=True <= 1.60x torch AMSGrad fused at sb3-64x64: " in printed
    assert "td-AmsGrad's fastest path (" in printed
    assert "SKIP DAmsGrad default <= 1.05x torch AMSGrad fused at mlp-10M (not run)" in printed
    assert "copy bandwidth " in report and "| MB/step | x floor | x kernel floor |" in report


def test_sac_throughput_reports_every_contender(tmp_path: Path) -> None:
    output = tmp_path / "sac.md"
    args = ("--rounds", "1", "--steps", "16", "--warmup", "24", "--learning-starts", "8", "--output", str(output))
    run_script("sac_throughput.py", *args, cwd=tmp_path)
    report = output.read_text()
    for contender in ("sb3-adam", "td-amsgrad", "td-amsgrad+callback", "sb3-adam+callback", "td-amsgrad+vmax-callback"):
        assert f"| {contender} |" in report
    assert "- td-amsgrad+vmax-callback vs td-amsgrad: " in report  # every checked target's per-round ratios


def test_sbx_throughput_reports_every_contender_and_the_target(tmp_path: Path) -> None:
    pytest.importorskip("sbx")
    output = tmp_path / "sbx.md"
    args = ("--rounds", "2", "--steps", "16", "--warmup", "24", "--learning-starts", "8", "--output", str(output))
    printed = run_script("sbx_throughput.py", *args, cwd=tmp_path)
    report = output.read_text()
    for contender in ("sbx-adam", "td-amsgrad", "td-amsgrad+callback"):
        assert f"| {contender} |" in report
    assert "- td-amsgrad+callback vs sbx-adam: " in report
    assert "td-amsgrad+callback fps >= 0.97x sbx-adam, wall clock: " in printed
    printed = run_script("sbx_throughput.py", *args[:-2], "--part", "train", cwd=tmp_path)
    assert "train calls per second" in printed and "td-amsgrad train calls/s >= 0.97x sbx-adam, cpu clock: " in printed
    kernels = {}  # the compiled step's table: contender -> (fused loops, copies, arrays in)
    for line in printed.split("### the compiled training step")[1].splitlines():
        cells = [cell.strip() for cell in line.strip("| ").split("|")]
        if len(cells) == 4 and cells[1].isdigit():
            kernels[cells[0]] = tuple(int(cell) for cell in cells[1:])
    assert set(kernels) == {"sbx-adam", "td-amsgrad", "td-amsgrad+callback"}
    # td-AmsGrad adds v_max and t-Adam's reductions (loops) and the v_max arrays (state in) to Adam's step
    assert kernels["td-amsgrad"][0] > kernels["sbx-adam"][0] > 0 and kernels["td-amsgrad"][2] > kernels["sbx-adam"][2]


def test_td_breakdown_prints_every_part(tmp_path: Path) -> None:
    printed = run_script("td_breakdown.py", "--rounds", "1", "--steps", "1", cwd=tmp_path)
    parts = ("torch AMSGrad fused", "DAmsGrad default", "td-AmsGrad default", "td-AmsGrad reduction", "read g, m, v once")
    for part in (*parts, "fused kernel with grad_scale", "CPU: "):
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


def test_the_traffic_model_counts_each_pass_over_each_tensor() -> None:
    step_time = benchmark_module("step_time")
    chunk = step_time.t_momentum._CHUNK
    shapes = [(chunk + 1,), (3, 4)]  # one tensor above a chunk, one within
    traffic = step_time.traffic_by_contender()
    assert set(traffic) == set(step_time.contenders())  # every contender has an estimate
    # torch's kernel: 9 floats of 4 bytes per element; DAmsGrad's beta3 pass adds 2
    assert step_time.bytes_per_step(traffic[step_time.FUSED_BASELINE], shapes) == 9 * 4 * (chunk + 13)
    assert step_time.bytes_per_step(traffic[step_time.DEFAULT], shapes) == 11 * 4 * (chunk + 13)
    # td: the reduction (3) over all, the small tensor's lerp of m (3) over the 12 elements within a chunk
    assert step_time.bytes_per_step(traffic[step_time.TD_DEFAULT], shapes) == (14 * (chunk + 13) + 3 * 12) * 4
    # the replacement count adds two floats and two bool bytes per element; float64 doubles the floats only
    tracked = traffic[f"{step_time.DEFAULT}, track_replacements=True"]
    assert step_time.bytes_per_step(tracked, [(10,)], itemsize=8) == 13 * 8 * 10 + 2 * 10
    assert step_time.copy_bandwidth(1000, 0.5) == 4000.0  # read and written once


def make_timings(step_time: ModuleType, name: str, ratios: dict[str, float]) -> Any:
    """Timings of two rounds in which each contender's step takes its ratio to a 1 ms fused baseline."""
    per_round = {label: [1e-3 * ratio, 2e-3 * ratio] for label, ratio in ratios.items()}
    timings = step_time.Timings(name, 10, 1, 1, per_round, copy_bytes=1000, copy_seconds=[1e-6, 2e-6])
    timings.step_bytes = {label: 1000 for label in ratios}
    return timings


def test_the_targets_give_a_verdict_for_each_size_and_name_the_fastest_td_path() -> None:
    step_time = benchmark_module("step_time")
    fused, default, td, compiled = step_time.FUSED_BASELINE, step_time.DEFAULT, step_time.TD_DEFAULT, step_time.TD_COMPILED
    paths = {label: 3.0 for label in step_time.TD_PATHS}
    d_compiled = step_time.D_COMPILED
    large = {**paths, fused: 1.0, step_time.FOREACH_BASELINE: 2.0, default: 1.04, d_compiled: 0.9, td: 1.5, compiled: 1.4}
    small = {**paths, fused: 1.0, step_time.FOREACH_BASELINE: 1.0, default: 1.06, d_compiled: 1.07, td: 1.55, compiled: 1.7}
    results = {"mlp-10M": make_timings(step_time, "mlp-10M", large), "sb3-64x64": make_timings(step_time, "sb3-64x64", small)}
    lines = step_time.check_targets(results)
    assert f"PASS {default} <= 1.05x {fused} at mlp-10M: 1.040x" in "\n".join(lines)
    assert f"FAIL {default} <= 1.05x {fused} at sb3-64x64: 1.060x" in "\n".join(lines)
    assert f"PASS {d_compiled} <= 1.05x {fused} at mlp-10M: 0.900x" in "\n".join(lines)
    assert f"FAIL {d_compiled} <= 1.05x {fused} at sb3-64x64: 1.070x" in "\n".join(lines)
    assert f"FAIL {td} <= 1.45x {fused} at mlp-10M: 1.500x" in "\n".join(lines)
    assert f"PASS {compiled} <= 1.45x {fused} at mlp-10M: 1.400x" in "\n".join(lines)
    assert f"PASS {td} <= 1.60x {fused} at sb3-64x64: 1.550x" in "\n".join(lines)
    assert f"SKIP {default} <= 1.05x {fused} at paper-5x100 (not run)" in lines
    fastest = [line for line in lines if "fastest path" in line]
    assert len(fastest) == 2
    at_10m = f"PASS td-AmsGrad's fastest path ({compiled}, needs compiled=True) <= 1.45x {fused} at mlp-10M"
    assert fastest[0].startswith(at_10m)
    assert fastest[0].endswith(f"; {td}: 1.500x")
    assert fastest[1].startswith(f"PASS td-AmsGrad's fastest path ({td}, needs no compiled=True) <= 1.60x")
    # the floor: 1000 bytes at 2000 bytes per 1 us (then per 2 us) take 0.5 (then 1) us, against 1 (then 2) ms
    assert results["mlp-10M"].bandwidth() == pytest.approx(1.5e9)
    assert results["mlp-10M"].over_floor(fused) == pytest.approx(2000.0)
    assert results["mlp-10M"].over_floor(default) == pytest.approx(2080.0)
    # at the kernel's rate: the same bytes in 1.04x its time
    assert results["mlp-10M"].over_kernel_floor(default) == pytest.approx(1.04)
    results["mlp-10M"].step_bytes[td] = 2000  # twice the kernel's bytes in 1.5x its time
    assert results["mlp-10M"].over_kernel_floor(td) == pytest.approx(0.75)
