"""The ``nonstationary`` experiment: the CLI in a tiny configuration, and v_max replacement after the drop."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch

from sb3_damsgrad.experiments import nonstationary
from sb3_damsgrad.experiments.cli import main
from sb3_damsgrad.experiments.common.networks import make_network
from sb3_damsgrad.experiments.common.seeds import check_seeds, stream_seeds
from sb3_damsgrad.experiments.common.variants import Variant, expand_variants, parse_variant
from sb3_damsgrad.experiments.nonstationary import Config, RandomFunction

STEPS_PER_PHASE = 400
SCALES = (1.0, 10.0, 0.1, 1.0)
LOG_EVERY = 50
# beta2 = 0.99 and beta3 = 0.995 shrink the paper's timescales (1e3 and 1e5 updates) so that d-AmsGrad
# forgets the x10 phase's v_max within a few hundred updates; beta3 must stay above beta2, or it is Adam
TINY = [
    "nonstationary",
    "--variants", "amsgrad",
    "--beta3", "0.995",
    "--betas", "0.9", "0.99",
    "--seeds", "1",
    "--steps", str(STEPS_PER_PHASE),
    "--scales", *(f"{s:g}" for s in SCALES),
    "--log-every", str(LOG_EVERY),
    "--hidden", "32",
    "--layers", "2",
    "--batch-size", "32",
    "--no-progress",
]  # fmt: skip
VARIANTS = ["amsgrad", "d-amsgrad(beta3=0.995)", "td-amsgrad(beta3=0.995)"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    output = tmp_path_factory.mktemp("nonstationary")
    assert main([*TINY, "--output-dir", str(output)]) == 0
    return output


def test_writes_curves_summary_figure_and_report(tiny_run: Path) -> None:
    curves = pd.read_csv(tiny_run / "curves.csv")
    assert list(curves["variant"].unique()) == VARIANTS
    windows_per_run = len(SCALES) * STEPS_PER_PHASE // LOG_EVERY
    assert len(curves) == len(VARIANTS) * windows_per_run
    for _, run in curves.groupby("variant"):
        assert run["step"].tolist() == [LOG_EVERY * (i + 1) for i in range(windows_per_run)]
        assert run["updates"].sum() == len(SCALES) * STEPS_PER_PHASE
    assert curves["loss"].gt(0).all() and curves["replacement_rate"].between(0, 1).all()
    assert (curves["normalized_loss"] * curves["scale"] ** 2).to_numpy() == pytest.approx(curves["loss"].to_numpy())

    summary = pd.read_csv(tiny_run / "summary.csv")
    assert len(summary) == len(VARIANTS) * len(SCALES)
    assert summary["scale"].tolist() == list(SCALES) * len(VARIANTS)
    # the phase's mean of curves.csv's normalized_loss (weighted by updates), not of its raw loss
    adam = curves[(curves["variant"] == curves["variant"].iloc[0]) & (curves["phase"] == 1)]
    expected = (adam["normalized_loss"] * adam["updates"]).sum() / adam["updates"].sum()
    assert summary["normalized_loss_mean"].iloc[1] == pytest.approx(expected)

    assert (tiny_run / "nonstationary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (tiny_run / "nonstationary.md").read_text()
    for name in ("AMSGrad", "d-AmsGrad(beta3=0.995)", "td-AmsGrad(beta3=0.995)", "1/(1-beta3)", "updates per run"):
        assert name in report
    # the number of updates is stated next to each beta3 timescale: 1/(1-0.995) = 200
    assert f"| d-AmsGrad(beta3=0.995) | 0.995 | 200 | inf | {len(SCALES) * STEPS_PER_PHASE} | {STEPS_PER_PHASE} |" in report
    assert f"| AMSGrad | 1 | inf | inf | {len(SCALES) * STEPS_PER_PHASE} |" in report


def test_d_amsgrad_replaces_vmax_again_after_the_drop(tiny_run: Path) -> None:
    curves = pd.read_csv(tiny_run / "curves.csv")
    drop = SCALES.index(0.1) * STEPS_PER_PHASE
    # the first windows after the drop still carry the x10 phase's large errors
    after = curves[curves["step"] > drop + STEPS_PER_PHASE // 2]
    rates = {name: run["replacement_rate"] for name, run in after.groupby("variant")}
    assert rates["amsgrad"].max() < 1e-4
    for name in VARIANTS[1:]:
        assert rates[name].iloc[-4:].min() > 1e-4  # it keeps replacing until the end
        assert rates[name].mean() > 1e-3 > 10 * rates["amsgrad"].mean()
    # before the jump every optimizer replaces v_max often: v is still growing
    first_phase = curves[curves["phase"] == 0].groupby("variant")["replacement_rate"].mean()
    assert (first_phase > 0.05).all()


def test_prints_the_report(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    args = [*TINY, "--variants", "adam", "--beta3", "--steps", "20", "--log-every", "10", "--output-dir", str(tmp_path)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "Adam" in out and "updates per run" in out
    rates = pd.read_csv(tmp_path / "curves.csv")["replacement_rate"]
    assert (rates == 1.0).all()  # Adam: beta3 = beta2, v_max is always v


def test_variant_names() -> None:
    assert parse_variant("td-amsgrad") == Variant("td-amsgrad", "td-amsgrad", None)
    assert parse_variant("TD_AmsGrad(beta3=0.9990)") == Variant("td-amsgrad(beta3=0.999)", "td-amsgrad", 0.999)
    with pytest.raises(ValueError):
        parse_variant("sgd")
    with pytest.raises(ValueError):
        parse_variant("amsgrad(beta2=0.9)")
    names = [v.name for v in expand_variants(["amsgrad", "d-amsgrad(beta3=0.999)"], [0.999, 0.9999])]
    assert names == [
        "amsgrad",
        "d-amsgrad(beta3=0.999)",
        "td-amsgrad(beta3=0.999)",
        "d-amsgrad(beta3=0.9999)",
        "td-amsgrad(beta3=0.9999)",
    ]


def test_variant_beta3_is_kept_exactly() -> None:
    # 6 significant digits would make 0.9999995 beta3 = 1, t-AmsGrad, and merge it with 0.9999996
    swept = expand_variants(["t-adam"], [0.9999995], bases=("td-amsgrad",))
    assert swept == [Variant("t-adam", "t-adam"), Variant("td-amsgrad(beta3=0.9999995)", "td-amsgrad", 0.9999995)]
    named = expand_variants(["td-amsgrad(beta3=0.9999995)", "td-amsgrad(beta3=0.9999996)"])
    assert [v.beta3 for v in named] == [0.9999995, 0.9999996]
    # repeats are the same preset and beta3, however they are spelt
    assert len(expand_variants(["td-amsgrad(beta3=0.99990)", "td_amsgrad(beta3=9.999e-1)"], [0.9999], ("td-amsgrad",))) == 1
    for beta3 in (0.999, 0.9992, 0.9995, 0.9999, 0.99999):
        # the names of the committed results stay as they are, and a name reads back as its variant
        variant = parse_variant(f"td-amsgrad(beta3={beta3})")
        assert variant.name == f"td-amsgrad(beta3={beta3:g})" and parse_variant(variant.name) == variant


@pytest.mark.parametrize("option", [["--beta3", "1.5"], ["--variants", "amsgrad", "d-amsgrad(beta3=-0.1)"]])
def test_out_of_range_beta3_is_a_usage_error(option: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="beta3"):
        parse_variant("td-amsgrad(beta3=1.5)")
    with pytest.raises(ValueError, match="beta3"):
        expand_variants(["amsgrad"], [-0.1])
    with pytest.raises(SystemExit) as exit_info:
        main([*TINY, *option, "--output-dir", str(tmp_path / "out")])
    assert exit_info.value.code == 2 and "beta3" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before any run trained


def test_repeated_seeds_are_refused_before_any_run(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="repeat"):
        nonstationary.run(tmp_path / "out", ["adam"], [0, 1, 0], Config(steps_per_phase=10, log_every=10))
    assert not (tmp_path / "out").exists()


def test_variant_hyperparameters() -> None:
    assert parse_variant("adam").hyperparameters((0.9, 0.99)) == (0.99, math.inf)
    assert parse_variant("td-amsgrad").hyperparameters((0.9, 0.999)) == (0.99999, 1.0)
    assert parse_variant("t-amsgrad(beta3=0.9995)").hyperparameters((0.9, 0.999)) == (0.9995, 1.0)


def test_config_validation() -> None:
    assert Config(scales=(1.0, 2.0), steps_per_phase=10).total_steps == 20
    for scales in ((), (1.0, math.inf), (math.nan,), (0.0,)):
        with pytest.raises(ValueError, match="scales"):
            Config(scales=scales)
    with pytest.raises(ValueError, match="log_every"):
        Config(log_every=0)


def test_initialization_and_samples_draw_from_different_streams(monkeypatch: pytest.MonkeyPatch) -> None:
    config = Config(scales=(1.0,), steps_per_phase=2, log_every=1, hidden=8, layers=1, batch_size=16)
    model_seeds: list[int] = []
    batches: list[torch.Tensor] = []

    def recording_network(*args: Any, **kwargs: Any) -> torch.nn.Sequential:
        model_seeds.append(torch.initial_seed())
        return make_network(*args, **kwargs)

    def recording_target(self: RandomFunction, x: torch.Tensor) -> torch.Tensor:
        batches.append(x.clone())
        return target_forward(self, x)

    target_forward = RandomFunction.forward
    monkeypatch.setattr(nonstationary, "make_network", recording_network)
    monkeypatch.setattr(RandomFunction, "forward", recording_target)
    nonstationary.train(parse_variant("td-amsgrad"), 3, config)

    def first_batch(seed: int) -> torch.Tensor:
        return torch.randn(config.batch_size, config.input_dim, generator=torch.Generator().manual_seed(seed))

    model_seed, data_seed = stream_seeds(3)
    assert model_seeds == [model_seed] and model_seed != data_seed
    assert torch.equal(batches[0], first_batch(data_seed))
    assert not torch.equal(batches[0], first_batch(model_seed))


def test_stream_seeds_are_deterministic_and_distinct() -> None:
    seeds = [stream_seeds(seed) for seed in range(5)]
    assert seeds == [stream_seeds(seed) for seed in range(5)]
    assert len({s for pair in seeds for s in pair}) == 10


@pytest.mark.parametrize(("option", "name"), [(["--lr", "-1"], "lr=-1.0"), (["--betas", "0.9", "1.0"], "betas=(0.9, 1.0)")])
def test_learning_settings_damsgrad_refuses_are_usage_errors(
    option: list[str], name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*TINY, *option, "--output-dir", str(tmp_path / "out")]) == 2
    assert name in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before any run trained


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--seeds", "0"], "argument --seeds: 0 must be >= 1"),
        (["--first-seed", "-1"], "argument --first-seed: -1 must be >= 0"),
        (["--threads", "0"], "argument --threads: 0 must be >= 1"),
    ],
)
def test_negative_seeds_and_no_threads_are_usage_errors(
    option: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([*TINY, *option, "--output-dir", str(tmp_path / "out")])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="negative"):
        check_seeds([0, -1])


def test_a_swept_beta3_merges_with_a_preset_only_where_it_is_that_preset() -> None:
    names = lambda variants: [v.name for v in variants]  # noqa: E731
    # d-AmsGrad's and td-AmsGrad's own beta3 is 0.99999: the sweep adds nothing new
    named = ["td-amsgrad", "d-amsgrad(beta3=0.99999)"]
    # each under its preset's name, by which the reports find the proposal (its tables went missing)
    assert names(expand_variants(named, [0.99999])) == ["td-amsgrad", "d-amsgrad"]
    assert names(expand_variants(["t-adam", "td-amsgrad(beta3=0.99999)"], [])) == ["t-adam", "td-amsgrad"]
    # the Adam presets' beta3 is their beta2: an explicit beta3 is that preset only at the runs' --betas
    assert names(expand_variants(["t-adam", "t-adam(beta3=0.999)"], [])) == ["t-adam"]
    at_099 = expand_variants(["t-adam", "t-adam(beta3=0.999)"], [], betas=(0.9, 0.99))
    assert names(at_099) == ["t-adam", "t-adam(beta3=0.999)"]


def test_the_figure_leaves_the_callers_rng_alone(tiny_run: Path, tmp_path: Path) -> None:
    curves = pd.read_csv(tiny_run / "curves.csv")
    config = Config(scales=SCALES, steps_per_phase=STEPS_PER_PHASE, log_every=LOG_EVERY, hidden=32, layers=2, batch_size=32)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    nonstationary.plot_curves(curves, [parse_variant(name) for name in VARIANTS], config, tmp_path / "figure.png")
    assert torch.equal(torch.get_rng_state(), before) and (tmp_path / "figure.png").stat().st_size > 0


def test_the_end_columns_are_of_the_normalized_loss(tiny_run: Path) -> None:
    curves, summary = pd.read_csv(tiny_run / "curves.csv"), pd.read_csv(tiny_run / "summary.csv")
    for _, row in summary.iterrows():
        windows = curves[(curves["variant"] == row["variant"]) & (curves["phase"] == row["phase"])]
        end = windows[windows["step"] > windows["step"].max() - max(LOG_EVERY, STEPS_PER_PHASE // 10)]
        expected = (end["normalized_loss"] * end["updates"]).sum() / end["updates"].sum()
        assert row["normalized_loss_end_mean"] == pytest.approx(expected)


class _Stopped(Exception):
    pass


@pytest.mark.parametrize("module", ["nonstationary", "latent"])
def test_the_runs_betas_decide_an_adam_presets_own_beta3(module: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import importlib

    experiment = importlib.import_module(f"sb3_damsgrad.experiments.{module}")
    experiment = getattr(experiment, "cli", experiment)  # the module whose main calls run
    seen: list[str] = []

    def run(output_dir: Path, variants: list, *args: object, **kwargs: object) -> None:
        seen.extend(v.name for v in variants)
        raise _Stopped

    monkeypatch.setattr(experiment, "run", run)
    with pytest.raises(_Stopped):
        main(
            [
                module,
                "--variants",
                "t-adam",
                "t-adam(beta3=0.99)",
                "--betas",
                "0.9",
                "0.99",
                "--output-dir",
                str(tmp_path / "o"),
            ]
        )
    assert seen[0] == "t-adam" and "t-adam(beta3=0.99)" not in seen


def test_the_end_of_a_phase_is_reported_as_the_updates_it_covers() -> None:
    """The *_end columns cover the windows ending in a phase's last tenth, at least one: the report
    says how many updates that is (it said "last tenth" where one window of 20 was a third of 60)."""
    assert nonstationary.end_updates(Config()) == 150  # 1250 updates in windows of 50: the last 3 windows
    assert nonstationary.end_updates(Config(steps_per_phase=60, log_every=20)) == 20
    # windows of 50, 50, 30: those ending after update 80 (130 - one window of 50) cover 80 updates
    assert nonstationary.end_updates(Config(steps_per_phase=130, log_every=50)) == 80
    assert nonstationary.end_updates(Config(steps_per_phase=30, log_every=50)) == 30  # one window: the whole phase
    config = Config(steps_per_phase=60, log_every=20, scales=(1.0,))
    curves = pd.DataFrame(
        dict(variant="adam", seed=0, step=[20, 40, 60], updates=20, phase=0, scale=1.0,
             loss=[3.0, 2.0, 1.0], normalized_loss=[3.0, 2.0, 1.0], replacement_rate=0.5)
    )  # fmt: skip
    summary = nonstationary.summarize(curves, config)
    assert summary["normalized_loss_end_mean"].tolist() == [1.0]
    assert "whole phase / its last 20 updates" in nonstationary.report([parse_variant("adam")], [0], config, summary)


def _windows(**columns: Any) -> pd.DataFrame:
    """Hand-made curves: one row per logged window, ``normalized_loss`` equal to ``loss`` (scale 1 unless given)."""
    frame = pd.DataFrame(dict(variant="adam", seed=0, phase=0, scale=1.0, replacement_rate=0.5) | columns)
    if "normalized_loss" not in frame:
        frame["normalized_loss"] = frame["loss"] / frame["scale"] ** 2
    return frame


def test_a_phases_mean_weights_each_window_by_its_updates() -> None:
    """Windows of 50, 50 and 30 updates with losses 1, 1, 4: the phase's mean loss is 220 / 130 = 1.69,
    not the windows' plain mean, 2."""
    config = Config(steps_per_phase=130, log_every=50, scales=(1.0,))
    curves = _windows(step=[50, 100, 130], updates=[50, 50, 30], loss=[1.0, 1.0, 4.0])
    summary = nonstationary.summarize(curves, config)
    assert summary["normalized_loss_mean"].tolist() == pytest.approx([220 / 130])
    # the end: the windows ending after update 50 (130 - 80), 50 and 30 updates
    assert summary["normalized_loss_end_mean"].tolist() == pytest.approx([(50 + 120) / 80])


def test_the_spread_over_seeds_is_the_sample_standard_deviation() -> None:
    """Two seeds with phase losses 1 and 4: the _std columns hold their standard deviation (ddof=1, as
    pandas' std), 2.12, not their variance, 4.5."""
    config = Config(steps_per_phase=50, log_every=50, scales=(1.0,))
    curves = _windows(seed=[0, 1], step=50, updates=50, loss=[1.0, 4.0], replacement_rate=[0.2, 0.6])
    summary = nonstationary.summarize(curves, config)
    assert summary["normalized_loss_mean"].tolist() == pytest.approx([2.5])
    assert summary["normalized_loss_std"].tolist() == pytest.approx([np.std([1.0, 4.0], ddof=1)])
    assert summary["normalized_loss_end_std"].tolist() == pytest.approx([np.std([1.0, 4.0], ddof=1)])
    assert summary["rate_std"].tolist() == pytest.approx([np.std([0.2, 0.6], ddof=1)])


def test_the_phase_tables_cells_are_whole_phase_then_end() -> None:
    """Two phases of windows 20, 20, 20 (the end: the last window): each cell reads "<whole phase> / <end>",
    under "phase 1 (x1)", "phase 2 (x10)" (counted from 1, as the report's text)."""
    config = Config(steps_per_phase=60, log_every=20, scales=(1.0, 10.0))
    curves = _windows(
        step=[20, 40, 60, 80, 100, 120], updates=20, phase=[0, 0, 0, 1, 1, 1], scale=[1.0] * 3 + [10.0] * 3,
        loss=[3.0, 2.0, 1.0, 800.0, 500.0, 200.0], replacement_rate=[0.9, 0.6, 0.3, 0.5, 0.2, 0.05],
    )  # fmt: skip
    summary = nonstationary.summarize(curves, config)
    table = nonstationary.phase_table(summary, config, "normalized_loss")
    assert table.columns.tolist() == ["variant", "phase 1 (x1)", "phase 2 (x10)"]
    assert table.values.tolist() == [["Adam", "2 / 1", "5 / 2"]]
    rates = nonstationary.phase_table(summary, config, "rate")
    assert rates.values.tolist() == [["Adam", "0.6 / 0.3", "0.25 / 0.05"]]
    report = nonstationary.report([parse_variant("adam")], [0], config, summary)
    assert "| variant | phase 1 (x1) | phase 2 (x10) |\n|---|---|---|\n| Adam | 2 / 1 | 5 / 2 |\n" in report
    assert "| Adam | 0.6 / 0.3 | 0.25 / 0.05 |\n" in report
