"""The ``latent`` experiment: CPG data, the model's errors, and the CLI in a tiny configuration."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch

from sb3_damsgrad.experiments.cli import main
from sb3_damsgrad.experiments.common.seeds import stream_seeds
from sb3_damsgrad.experiments.common.variants import display_name, parse_variant
from sb3_damsgrad.experiments.latent import (
    GAITS,
    METRICS,
    Config,
    DataConfig,
    LatentDynamics,
    cpg_trajectories,
    evaluate,
    improvement_table,
    make_dataset,
    plot,
    run_all,
    summary_table,
    train,
    windows,
)

UPDATES = 120
TINY = [
    "latent",
    "--variants", "t-adam", "t-amsgrad", "td-amsgrad",
    "--beta3", "0.995",
    "--betas", "0.9", "0.99",
    "--seeds", "2",
    "--updates", str(UPDATES),
    "--eval-every", "60",
    "--log-every", "20",
    "--hidden", "16",
    "--layers", "2",
    "--latent-dim", "4",
    "--train-trajectories", "8",
    "--test-trajectories", "3",
    "--length", "24",
    "--horizon", "5",
    "--bootstrap-reps", "200",
    "--no-progress",
]  # fmt: skip
VARIANTS = ["t-adam", "t-amsgrad", "td-amsgrad", "td-amsgrad(beta3=0.995)"]
TINY_DATA = DataConfig(train_trajectories=4, test_trajectories=2, length=16)
TINY_CONFIG = Config(data=TINY_DATA, updates=30, hidden=8, layers=1, latent_dim=3, log_every=10, eval_every=20, horizon=4)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    output = tmp_path_factory.mktemp("latent")
    assert main([*TINY, "--output-dir", str(output)]) == 0
    return output


def test_writes_runs_curves_tables_figure_and_report(tiny_run: Path) -> None:
    runs = pd.read_csv(tiny_run / "runs.csv")
    assert runs[["variant", "seed"]].values.tolist() == [[v, s] for v in VARIANTS for s in (0, 1)]
    errors = runs[[name for name, _ in METRICS]].to_numpy()
    assert np.isfinite(errors).all() and (errors > 0).all()
    assert (runs["updates"] == UPDATES).all()

    curves = pd.read_csv(tiny_run / "curves.csv")
    assert len(curves) == len(runs) * UPDATES // 20
    assert curves["replacement_rate"].between(0, 1).all()
    evaluated = curves.dropna(subset=["state_1step"])
    assert evaluated["step"].unique().tolist() == [60, 120]
    # the run's row holds its last evaluation
    last = evaluated[evaluated["step"] == UPDATES].reset_index(drop=True)
    assert last["state_Tstep"].to_numpy() == pytest.approx(runs["state_Tstep"].to_numpy())

    summary = pd.read_csv(tiny_run / "summary.csv")
    assert len(summary) == len(VARIANTS) * len(METRICS)
    assert (summary["ci_low"] <= summary["mean"] + 1e-12).all() and (summary["mean"] <= summary["ci_high"] + 1e-12).all()
    improvement = pd.read_csv(tiny_run / "probability_of_improvement.csv")
    assert len(improvement) == (len(VARIANTS) - 1) * len(METRICS)
    assert improvement["probability"].between(0, 1).all()

    assert (tiny_run / "latent.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (tiny_run / "latent.md").read_text()
    # the updates of each run stated next to each beta3 timescale: 1/(1-0.995) = 200
    assert f"| td-AmsGrad(beta3=0.995) | 0.995 | 200 | 1 | {UPDATES} | 2 |" in report
    assert f"| t-AmsGrad | 1 | inf | 1 | {UPDATES} | 2 |" in report
    assert "| td-AmsGrad better than td-AmsGrad(beta3=0.995) |" in report


def test_replacement_rates_follow_beta3(tiny_run: Path) -> None:
    rates = pd.read_csv(tiny_run / "curves.csv").groupby("variant")["replacement_rate"]
    assert (rates.min()["t-adam"], rates.max()["t-adam"]) == (1.0, 1.0)  # beta3 = beta2: v_max is v
    # beta3 between beta2 and 1: v_max decays, so v replaces it more often than AMSGrad's
    assert rates.mean()["t-amsgrad"] < rates.mean()["td-amsgrad(beta3=0.995)"] < 1.0


def test_without_the_proposal_no_comparison(tmp_path: Path) -> None:
    args = [*TINY, "--variants", "t-adam", "t-amsgrad", "--beta3", "--seeds", "1", "--updates", "20", "--eval-every", "20"]
    assert main([*args, "--output-dir", str(tmp_path)]) == 0
    improvement = pd.read_csv(tmp_path / "probability_of_improvement.csv")
    assert improvement.empty and "probability" in improvement.columns
    assert "predicts better" not in (tmp_path / "latent.md").read_text()


def test_report_only_rewrites_the_report_from_the_saved_runs(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / "again"
    output.mkdir()
    for name in ("runs.csv", "curves.csv", "config.json"):
        (output / name).write_bytes((tiny_run / name).read_bytes())
    assert main([*TINY, "--output-dir", str(output), "--report-only"]) == 0
    for name in ("summary.csv", "probability_of_improvement.csv"):
        assert (output / name).read_text() == (tiny_run / name).read_text(), name
    assert "Paired by seed" in (output / "latent.md").read_text()
    assert main([*TINY, "--seeds", "1", "--output-dir", str(output), "--report-only"]) == 2
    assert "other runs" in capsys.readouterr().err
    # the report states the settings: runs trained with others are refused, not described with these
    assert main([*TINY, "--updates", "5000", "--output-dir", str(output), "--report-only"]) == 2
    assert "were trained with updates=120, not 5000" in capsys.readouterr().err
    assert main([*TINY, "--lr", "0.1", "--output-dir", str(output), "--report-only"]) == 2
    assert "were trained with lr=0.0003, not 0.1" in capsys.readouterr().err
    assert main([*TINY, "--output-dir", str(output), "--report-only"]) == 0
    assert (output / "latent.md").read_text() == (tiny_run / "latent.md").read_text()
    # the report keeps the command and versions the runs were trained with, not this process's
    saved = json.loads((output / "config.json").read_text())
    provenance = {"command": "sb3-damsgrad latent --jobs 2", "versions": "torch 0.0"}
    (output / "config.json").write_text(json.dumps({**saved, **provenance}))
    assert main([*TINY, "--output-dir", str(output), "--report-only", "--no-progress"]) == 0
    text = (output / "latent.md").read_text()
    assert "Command: `sb3-damsgrad latent --jobs 2`" in text and "Versions: torch 0.0. " in text


def test_paired_differences_see_what_the_independent_bootstrap_cannot() -> None:
    """Seeds vary a lot and td-AmsGrad is lower by 1e-3 on every seed: rliable's P(X > Y) cannot
    tell (the spread hides it), the per-seed differences can."""
    rng = np.random.default_rng(0)
    seed_effect = rng.normal(0.5, 0.1, size=8)
    rows = []
    for variant, shift in (("td-amsgrad", -1e-3), ("t-adam", 0.0)):
        for seed, base in enumerate(seed_effect):
            rows.append({"variant": variant, "seed": seed, **{column: base + shift for column, _ in METRICS}})
    table = improvement_table(pd.DataFrame(rows).sample(frac=1.0, random_state=0), reps=500)
    row = table[table["metric"] == METRICS[0][0]].iloc[0]
    assert row["error_difference"] == pytest.approx(-1e-3)
    assert row["difference_ci_low"] == pytest.approx(-1e-3) and row["difference_ci_high"] == pytest.approx(-1e-3)
    assert row["lower_on_seeds"] == "8/8" and row["ci_low"] < 0.5 < row["ci_high"]


def test_the_probability_of_improvement_is_that_of_the_lower_error() -> None:
    """Errors: lower is better. td-AmsGrad's errors 1..5 against t-Adam's 2..6: of the 25 pairs
    td-AmsGrad's is lower in 15 and ties in 4 (each counts half), so P = 17/25, not 8/25."""
    rows = [{"variant": variant, "seed": seed, **{column: float(seed + 1 + shift) for column, _ in METRICS}}
            for variant, shift in (("td-amsgrad", 0), ("t-adam", 1)) for seed in range(5)]  # fmt: skip
    row = improvement_table(pd.DataFrame(rows), reps=300).iloc[0]
    assert row["probability"] == pytest.approx(17 / 25)
    assert row["ci_low"] <= row["probability"] <= row["ci_high"]
    assert row["error_difference"] == pytest.approx(-1.0) and row["lower_on_seeds"] == "5/5"


def test_cpg_legs_settle_into_the_gait() -> None:
    config = replace(TINY_DATA, length=200, phase_noise=0.0, observation_noise=0.0, frequency_jitter=0.0)
    states, gaits = cpg_trajectories(12, config, np.random.default_rng(0))
    assert states.shape == (12, 200, 18) and set(gaits) <= set(GAITS)
    for trajectory, gait in zip(states, gaits):
        # left coxa angles (joints 0, 3, 6), second half: the coupling has pulled the legs into the pattern
        coxa = trajectory[100:, [0, 3, 6]]
        phases = np.asarray(GAITS[gait][1][:3])
        for a in range(3):
            for b in range(a + 1, 3):
                expected = np.cos(2 * np.pi * (phases[a] - phases[b]))
                assert np.corrcoef(coxa[:, a], coxa[:, b])[0, 1] == pytest.approx(expected, abs=0.05)


def test_dataset_is_seeded_standardized_and_held_out() -> None:
    train, test = make_dataset(TINY_DATA)
    again, test_again = make_dataset(TINY_DATA)
    assert np.array_equal(train, again) and np.array_equal(test, test_again)
    flat = train.reshape(-1, train.shape[-1])
    assert flat.mean(axis=0) == pytest.approx(np.zeros(18), abs=1e-5)
    assert flat.std(axis=0) == pytest.approx(np.ones(18), abs=1e-4)
    # more training trajectories leave the held-out trajectories as they are, up to the standardization
    _, test_more = make_dataset(replace(TINY_DATA, train_trajectories=9))
    for joint in range(18):
        assert np.corrcoef(test[..., joint].ravel(), test_more[..., joint].ravel())[0, 1] == pytest.approx(1.0, abs=1e-6)
    assert not np.array_equal(make_dataset(replace(TINY_DATA, seed=1))[1], test)


def test_evaluate_windows_and_one_step_horizon() -> None:
    trajectories = torch.from_numpy(make_dataset(TINY_DATA)[1])
    cut = windows(trajectories, 5)
    assert cut.shape == (2 * 3, 6, 18)  # 16 states: windows start at 0, 5, 10
    # grouped by start: every trajectory's first window, then every second window, ...
    assert torch.equal(cut[1], trajectories[1, :6]) and torch.equal(cut[2, 0], trajectories[0, 5])
    assert torch.equal(cut[5, -1], trajectories[1, 15])
    torch.manual_seed(0)
    model = LatentDynamics(18, 3, hidden=8, layers=1).eval()
    one = evaluate(model, trajectories, horizon=1)
    assert one["state_Tstep"] == pytest.approx(one["state_1step"])
    assert one["latent_Tstep"] == pytest.approx(one["latent_1step"])
    with pytest.raises(ValueError, match="horizon"):
        windows(trajectories, 16)


def test_the_four_errors_against_a_model_worked_out_by_hand() -> None:
    """A model whose latent is the first two state dimensions, whose dynamics stand still and whose
    decoder says 0: each error follows from the states alone (squared errors, not absolute ones)."""
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 7, 4))  # 3 trajectories of 7 states
    model = SimpleNamespace(
        encode=lambda x: (x[..., :2], None), predict=lambda z: z, decoder=lambda z: torch.zeros(*z.shape[:-1], 4)
    )
    errors = evaluate(model, torch.from_numpy(states), horizon=3)  # type: ignore[arg-type]
    z = states[..., :2]
    variance = z.reshape(-1, 2).var(axis=0, ddof=1).sum()
    cut = np.concatenate([states[:, 0:4], states[:, 3:7]])  # windows of 4 states start at 0 and 3
    assert errors["state_1step"] == pytest.approx(np.mean(states[:, 1:] ** 2))
    assert errors["state_Tstep"] == pytest.approx(np.mean(cut[:, 1:] ** 2))
    assert errors["latent_1step"] == pytest.approx(np.mean(((z[:, :-1] - z[:, 1:]) ** 2).sum(-1)) / variance)
    held = cut[:, :1, :2]  # the rollout stays at each window's first latent
    assert errors["latent_Tstep"] == pytest.approx(np.mean(((held - cut[:, 1:, :2]) ** 2).sum(-1)) / variance)


def test_loss_trains_the_encoder_through_the_bootstrapped_target(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    model = LatentDynamics(18, 3, hidden=8, layers=1)
    x, x_next = torch.randn(2, 5, 18).unbind(0)

    def encoder_gradients() -> list[torch.Tensor]:
        model.zero_grad()
        torch.manual_seed(1)  # the same sample of z each time
        model.loss(x, x_next, kl_weight=0.0, latent_weight=1.0).backward()
        return [p.grad.clone() for p in model.encoder.parameters()]  # type: ignore[union-attr]

    through_target = encoder_gradients()
    # the same loss with the target encode(x_next) detached: the encoder then learns only through z,
    # which is what the comparison must tell apart (latent_weight=0 would drop the z path as well)
    encode = model.encode
    detached = lambda s: tuple(t.detach() for t in encode(s)) if s is x_next else encode(s)  # noqa: E731
    monkeypatch.setattr(model, "encode", detached)
    without_target = encoder_gradients()
    assert any(not torch.allclose(a, b) for a, b in zip(through_target, without_target))


def test_eval_every_must_be_a_multiple_of_log_every(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # evaluations happen at the end of a logged window only: eval_every=150 with log_every=100 would evaluate at 300
    with pytest.raises(ValueError, match="eval_every"):
        Config(updates=300, log_every=100, eval_every=150)
    assert Config(updates=300, log_every=50, eval_every=150).eval_every == 150
    assert main([*TINY, "--eval-every", "30", "--output-dir", str(tmp_path / "out")]) == 2
    assert "eval_every" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before any run trained


def test_repeated_seeds_are_refused_before_any_run(tmp_path: Path) -> None:
    from sb3_damsgrad.experiments.latent import run

    with pytest.raises(ValueError, match="repeat"):
        run(tmp_path / "out", ["t-adam"], [0, 0, 1], TINY_CONFIG)
    assert not (tmp_path / "out").exists()


def test_parallel_runs_equal_serial_runs() -> None:
    variants = [parse_variant("t-amsgrad"), parse_variant("td-amsgrad(beta3=0.99)")]
    serial, serial_curves = run_all(variants, [3], TINY_CONFIG, jobs=1)
    parallel, parallel_curves = run_all(variants, [3], TINY_CONFIG, jobs=2)
    pd.testing.assert_frame_equal(serial.drop(columns="wall_s"), parallel.drop(columns="wall_s"))
    pd.testing.assert_frame_equal(serial_curves, parallel_curves)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="horizon"):
        Config(data=TINY_DATA, horizon=16)
    with pytest.raises(ValueError, match="updates"):
        Config(updates=0)
    with pytest.raises(ValueError, match="kl_weight"):
        Config(kl_weight=-1.0)
    with pytest.raises(ValueError, match="latent_weight=inf must be finite"):
        Config(latent_weight=math.inf)
    with pytest.raises(ValueError, match="length"):
        DataConfig(length=1)
    with pytest.raises(ValueError, match="dt"):
        DataConfig(dt=0.0)


def test_initialization_and_batches_draw_from_different_streams(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, torch.Tensor]] = []
    loss = LatentDynamics.loss

    def recording_loss(self: LatentDynamics, x: torch.Tensor, *args: Any) -> torch.Tensor:
        # inside the run the global generator is the one seeded for the initialization
        calls.append((torch.initial_seed(), x.clone()))
        return loss(self, x, *args)

    monkeypatch.setattr(LatentDynamics, "loss", recording_loss)
    train(parse_variant("td-amsgrad"), 3, replace(TINY_CONFIG, updates=10, log_every=10, eval_every=10))
    train_states = torch.from_numpy(make_dataset(TINY_CONFIG.data)[0])
    states = train_states[:, :-1].reshape(-1, train_states.shape[-1])

    def first_batch(seed: int) -> torch.Tensor:
        return states[torch.randint(len(states), (TINY_CONFIG.batch_size,), generator=torch.Generator().manual_seed(seed))]

    model_seed, data_seed = stream_seeds(3)
    assert calls[0][0] == model_seed != data_seed
    assert torch.equal(calls[0][1], first_batch(data_seed))
    assert not torch.equal(calls[0][1], first_batch(model_seed))


def test_a_learning_rate_damsgrad_refuses_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*TINY, "--lr", "-1", "--output-dir", str(tmp_path / "out")]) == 2
    assert "lr=-1.0" in capsys.readouterr().err
    assert main([*TINY, "--betas", "1.5", "0.999", "--output-dir", str(tmp_path / "out")]) == 2
    assert "betas" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_summary_cis_do_not_depend_on_the_order_of_the_seeds() -> None:
    rng = np.random.default_rng(0)
    rows = [
        {"variant": v, "seed": s, **{c: rng.normal(1.0 + i, 0.5) for c, _ in METRICS}}
        for i, v in enumerate(("t-adam", "td-amsgrad"))
        for s in range(6)
    ]
    runs = pd.DataFrame(rows)
    variants = [parse_variant("t-adam"), parse_variant("td-amsgrad")]
    shuffled = runs.sample(frac=1.0, random_state=1)
    pd.testing.assert_frame_equal(summary_table(shuffled, variants, reps=200), summary_table(runs, variants, reps=200))


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_the_figure_is_drawn_when_every_run_diverged(tmp_path: Path, value: float) -> None:
    """NaN errors everywhere (e.g. an lr far too large): the report and figure are still written;
    a log scale over no positive value made matplotlib refuse the figure after the whole grid."""
    variants = [parse_variant("t-adam"), parse_variant("td-amsgrad")]
    nan = value
    runs = pd.DataFrame(
        [{"variant": v.name, "seed": s, "updates": 20, **{c: nan for c, _ in METRICS}} for v in variants for s in (0, 1)]
    )
    curves = pd.DataFrame(
        [
            {
                "variant": v.name,
                "seed": 0,
                "step": 10,
                "state_Tstep": nan,
                "latent_1step": nan,
                "loss": nan,
                "replacement_rate": 0.5,
            }
            for v in variants
        ]
    )
    summary = pd.DataFrame(
        [{"variant": v.name, "metric": c, "mean": nan, "ci_low": nan, "ci_high": nan} for v in variants for c, _ in METRICS]
    )
    plot(runs, curves, summary, variants, tmp_path / "latent.png")
    assert (tmp_path / "latent.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_summary_is_the_mean_over_seeds() -> None:
    """Errors 1, 2, 9 over three seeds: the mean is 4 (the median, 2, would hide the bad seed)."""
    errors = (1.0, 2.0, 9.0)
    runs = pd.DataFrame([{"variant": "t-adam", "seed": s, **{c: e for c, _ in METRICS}} for s, e in enumerate(errors)])
    summary = summary_table(runs, [parse_variant("t-adam")], reps=200)
    assert summary["mean"].tolist() == pytest.approx([4.0] * len(METRICS))
    assert (summary["ci_low"] <= 4.0).all() and (summary["ci_high"] >= 4.0).all()
    assert (summary["ci_low"] < summary["ci_high"]).all()


def test_the_paired_difference_ci_encloses_the_difference() -> None:
    """Per-seed differences that vary (-3..+2): the CI of the errors' difference, negated back from the
    negated scores, must have its ends swapped, or its low end lies above the difference."""
    differences = [-3.0, -1.0, 0.5, 2.0, -2.0, -1.5]
    rows = []
    for seed, difference in enumerate(differences):
        rows.append({"variant": "t-adam", "seed": seed, **{c: 10.0 + seed for c, _ in METRICS}})
        rows.append({"variant": "td-amsgrad", "seed": seed, **{c: 10.0 + seed + difference for c, _ in METRICS}})
    table = improvement_table(pd.DataFrame(rows), reps=500)
    assert table["error_difference"].tolist() == pytest.approx([np.mean(differences)] * len(METRICS))
    assert (table["difference_ci_low"] < table["error_difference"]).all()
    assert (table["error_difference"] < table["difference_ci_high"]).all()
    assert (table["lower_on_seeds"] == "4/6").all()


def _markdown_rows(text: str, header_start: str) -> list[dict[str, str]]:
    """The rows of the markdown table in ``text`` whose header line starts with ``header_start``, by column."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    header = [cell.strip() for cell in lines[start].strip("|").split("|")]
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append(dict(zip(header, (cell.strip() for cell in line.strip("|").split("|")))))
    return rows


def test_the_reported_errors_are_the_summarys_under_their_titles(tiny_run: Path) -> None:
    """Each cell of latent.md's error table is summary.csv's mean [low, high] of that variant and error,
    under that error's title (spelt out here: a swap of METRICS' titles must not pass unseen)."""
    titles = {
        "state_1step": "state, 1-step",
        "state_Tstep": "state, T-step",
        "latent_1step": "latent, 1-step",
        "latent_Tstep": "latent, T-step",
    }
    summary = pd.read_csv(tiny_run / "summary.csv", float_precision="round_trip")
    rows = {row["variant"]: row for row in _markdown_rows((tiny_run / "latent.md").read_text(), "| variant | state, ")}
    assert len(rows) == len(VARIANTS)
    for row in summary.itertuples(index=False):
        cell = rows[display_name(str(row.variant))][titles[str(row.metric)]]
        assert cell == f"{row.mean:.4g} [{row.ci_low:.4g}, {row.ci_high:.4g}]"
    # the 1-step and T-step errors differ, so a cell under the wrong title would not match
    state = summary[summary["metric"].isin(["state_1step", "state_Tstep"])].pivot(index="variant", columns="metric")
    assert (state["mean"]["state_1step"] != state["mean"]["state_Tstep"]).all()


def test_the_last_short_window_is_the_mean_over_its_own_updates(monkeypatch: pytest.MonkeyPatch) -> None:
    """25 updates logged every 10: the last window has 5 updates, and its loss is their mean."""
    losses: list[float] = []
    loss = LatentDynamics.loss

    def recording_loss(self: LatentDynamics, *args: Any) -> torch.Tensor:
        value = loss(self, *args)
        losses.append(value.item())
        return value

    monkeypatch.setattr(LatentDynamics, "loss", recording_loss)
    _, curves = train(parse_variant("t-adam"), 0, replace(TINY_CONFIG, updates=25, log_every=10, eval_every=10))
    assert curves["step"].tolist() == [10, 20, 25] and len(losses) == 25
    assert curves["loss"].tolist() == pytest.approx([np.mean(losses[:10]), np.mean(losses[10:20]), np.mean(losses[20:])])
