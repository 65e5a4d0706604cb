"""`sb3-damsgrad rl` in a tiny configuration: runs, resume, report files, the dask backend."""

from __future__ import annotations

import json
import shlex
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sb3_damsgrad.experiments.cli import main
from sb3_damsgrad.experiments.common.variants import Variant, expand_variants, parse_variant
from sb3_damsgrad.experiments.rl import grid, results
from sb3_damsgrad.experiments.rl.results import improvement_table

TINY = ["--algos", "td3", "--envs", "InvertedPendulumBulletEnv-v0", "--seeds", "1", "--steps", "200",
        "--eval-freq", "100", "--eval-episodes", "1", "--hyperparams", "learning_starts:100", "--log-freq", "50",
        "--bootstrap-reps", "100"]  # fmt: skip


def test_variants_parse_presets_beta3_and_torch_adam() -> None:
    assert parse_variant("td-amsgrad(beta3=0.999)") == Variant("td-amsgrad(beta3=0.999)", "td-amsgrad", 0.999)
    assert parse_variant("torch-adam").hyperparameters() == (None, float("inf"))
    assert parse_variant("t-adam").hyperparameters() == (0.999, 1.0)
    assert [v.name for v in expand_variants(["t-adam", "td-amsgrad"], [0.999, 0.999], bases=("td-amsgrad",))] == [
        "t-adam", "td-amsgrad", "td-amsgrad(beta3=0.999)",
    ]  # fmt: skip
    # a beta3 the preset already has is that preset: trained once, not twice under two names
    assert [v.name for v in expand_variants(["td-amsgrad", "t-adam"], [0.99999, 0.999], bases=("td-amsgrad",))] == [
        "td-amsgrad", "t-adam", "td-amsgrad(beta3=0.999)",
    ]  # fmt: skip
    # an Adam preset's own beta3 is its beta2, so it depends on the runs' betas
    assert [v.name for v in expand_variants(["t-adam", "t-adam(beta3=0.999)", "adam(beta3=0.99)"])] == [
        "t-adam",
        "adam(beta3=0.99)",
    ]
    named = ["t-adam", "t-adam(beta3=0.999)", "adam(beta3=0.99)"]
    # at beta2 = 0.99, adam(beta3=0.99) is the adam preset, and named so
    assert [v.name for v in expand_variants(named, betas=(0.9, 0.99))] == ["t-adam", "t-adam(beta3=0.999)", "adam"]
    with pytest.raises(ValueError, match="name"):
        parse_variant("sgd")
    with pytest.raises(ValueError, match="beta3"):
        parse_variant("torch-adam(beta3=0.9)")


def test_rl_runs_reports_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "rl"
    args = [*TINY, "--variants", "t-adam", "td-amsgrad(beta3=0.999)", "--jobs", "2", "--output-dir", str(out)]
    assert main(["rl", *args]) == 0
    for name in ("report.md", "curves.png", "curves.csv", "scores.csv", "final_scores.csv", "runs.csv",
                 "probability_of_improvement.csv", "replacement_rates.csv"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    scores = pd.read_csv(out / "scores.csv")
    assert sorted(scores["variant"]) == ["t-adam", "td-amsgrad(beta3=0.999)"]
    assert (scores["optimizer_updates"] > 0).all() and (scores["runs"] == 1).all()
    assert scores.set_index("variant").loc["td-amsgrad(beta3=0.999)", "1/(1-beta3)"] == pytest.approx(1000)
    rates = pd.read_csv(out / "replacement_rates.csv")
    assert set(rates["variant"]) == {"t-adam", "td-amsgrad(beta3=0.999)"}
    assert rates["rate"].between(0, 1).all()
    assert (rates[rates["variant"] == "t-adam"]["rate"] == 1.0).all()  # beta3 = beta2 is Adam: always replaced
    report = (out / "report.md").read_text()
    assert "IQM" in report and "td-amsgrad" in report

    run_json = next(out.glob("runs/**/run.json"))
    before = run_json.stat().st_mtime_ns
    assert main(["rl", *args]) == 2  # a folder of results is written over only when told
    assert main(["rl", *args, "--overwrite"]) == 0  # finished runs are skipped
    assert run_json.stat().st_mtime_ns == before
    info = json.loads(run_json.read_text())
    assert "-m rl_zoo3.train" in info["command"] and info["wall_time_s"] > 0
    assert shlex.split(info["command"]) == info["args"]  # the command line, quoted as a shell takes it

    # the runs' logs are not committed: --report-only writes the same report from the CSVs alone
    written = ("report.md", "scores.csv", "probability_of_improvement.csv", "final_scores.csv", "curves.csv",
               "replacement_rates.csv", "runs.csv", "curves.png")  # fmt: skip
    before = {name: (out / name).read_bytes() for name in written}
    shutil.rmtree(out / "runs")
    assert main(["rl", *args, "--report-only"]) == 0
    for name in written:
        assert (out / name).read_bytes() == before[name], name
    other_steps = [*args]
    other_steps[other_steps.index("--steps") + 1] = "400"
    assert main(["rl", *other_steps, "--report-only"]) == 2  # the report would state settings the runs lacked
    assert main(["rl", *args, "--seeds", "2", "--report-only"]) == 2  # runs the CSVs do not hold


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--steps", "300", "steps=200, not 300"),
        ("--log-freq", "25", "log_freq=50, not 25"),
        ("--hyperparams", "learning_starts:50", "overrides=('learning_starts:100',), not ('learning_starts:50',)"),
    ],
)
def test_rl_refuses_to_resume_with_other_settings(
    option: str, value: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Finished runs are skipped and YAMLs reused: other settings would mix into one report."""
    out = tmp_path / "rl"
    args = [*TINY, "--variants", "td-amsgrad", "--output-dir", str(out)]
    assert main(["rl", *args]) == 0
    changed = [*args]
    changed[changed.index(option) + 1] = value
    run_json = next(out.glob("runs/**/run.json"))
    before = run_json.stat().st_mtime_ns
    assert main(["rl", *changed, "--overwrite"]) == 2
    assert message in capsys.readouterr().err and run_json.stat().st_mtime_ns == before


def test_a_finished_run_with_a_spaced_override_is_resumed(tmp_path: Path) -> None:
    from sb3_damsgrad.experiments.rl.grid import Run, RunConfig, check_resumable, command, recorded_settings

    config = RunConfig(tmp_path, steps=200, eval_freq=100, overrides=("train_freq:(1, 'episode')", "gamma:0.9"))
    run = Run("td3", "InvertedPendulumBulletEnv-v0", parse_variant("td-amsgrad"), 0)
    args = command(run, config, tmp_path / "td3.yml")
    run.folder(config).mkdir(parents=True)
    (run.folder(config) / "run.json").write_text(json.dumps({"command": " ".join(args), "args": args}))
    assert recorded_settings(json.loads((run.folder(config) / "run.json").read_text()))["overrides"] == config.overrides
    check_resumable([run], config)  # the same settings: nothing to refuse


def test_rl_on_a_local_dask_cluster(tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed")
    out = tmp_path / "dask"
    args = [*TINY, "--seeds", "2", "--variants", "td-amsgrad", "--backend", "dask", "--jobs", "2", "--output-dir", str(out)]
    assert main(["rl", *args]) == 0
    runs = pd.read_csv(out / "runs.csv")
    assert sorted(runs["seed"]) == [0, 1] and (runs["optimizer_updates"] > 0).all()


def test_bootstrap_cis_are_reproducible_and_leave_numpy_alone() -> None:
    import numpy as np

    from sb3_damsgrad.experiments.common.stats import improvements, interval_estimates

    rng = np.random.default_rng(0)
    scores = {name: rng.normal(loc, 10.0, size=(5, 1)) for name, loc in (("a", 100.0), ("b", 110.0), ("c", 90.0))}
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    mean = lambda x: np.array([np.mean(x)])  # noqa: E731
    first = interval_estimates(scores, mean, 200, seed=0)[1]
    second = interval_estimates(scores, mean, 200, seed=0)[1]
    other = interval_estimates(scores, mean, 200, seed=1)[1]
    for name in scores:
        np.testing.assert_array_equal(first[name], second[name])
    assert any(not np.array_equal(first[name], other[name]) for name in scores)
    # an entry's CI does not depend on the other entries or their order
    alone = interval_estimates({"c": scores["c"]}, mean, 200, seed=0)[1]
    reordered = interval_estimates(dict(reversed(list(scores.items()))), mean, 200, seed=0)[1]
    for name in scores:
        np.testing.assert_array_equal(reordered[name], first[name])
    np.testing.assert_array_equal(alone["c"], first["c"])
    by_seed = {name: pd.Series(values.ravel()) for name, values in scores.items()}
    assert improvements(by_seed, "a", 200, seed=0) == improvements(by_seed, "a", 200, seed=0)
    # the caller's global RNG state is as it was
    np.testing.assert_array_equal(np.random.get_state()[1], before)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--variants", "tdamsgrad"], "tdamsgrad"),
        (["--algos", "sacc"], "algo='sacc'"),
        (["--envs", "InvertedPendulumBulletEnv-v1"], "env='InvertedPendulumBulletEnv-v1'"),
        (["--eval-freq", "300"], "never be evaluated"),
        (["--seeds", "0"], "argument --seeds: 0 must be >= 1"),
        (["--eval-episodes", "0"], "argument --eval-episodes: 0 must be >= 1"),
        (["--jobs", "0"], "argument --jobs: 0 must be >= 1"),
        (["--hyperparams", "nocolon"], "'nocolon' is not name:value"),
        (["--hyperparams", "gamma:(0.9"], "is not a Python expression"),
        # rl_zoo3 evaluates the value in every run, where a bare word is a NameError
        (["--hyperparams", "learning_rate:lin_7e-4"], "rl_zoo3 cannot evaluate 'lin_7e-4' (NameError"),
        (["--algos", "her", "--envs", "FetchReach-v1"], "no hyperparameters for algo='her'"),  # her.yml, no algo
        (["--algos", "crossq"], "crossq hyperparameters for env='InvertedPendulumBulletEnv-v0' (nor for"),
        # rl_zoo3 would replace the whole entry, and with it the variant's optimizer or its callbacks
        (["--hyperparams", "policy_kwargs:dict(net_arch=[64, 64])"], "'policy_kwargs' cannot be overridden"),
        (["--hyperparams", "callback:[]"], "'callback' cannot be overridden"),
        (["--algos", "ars", "--envs", "HalfCheetahBulletEnv-v0"], "algo='ars' trains without a gradient optimizer"),
        (["--algos", "a2c", "--envs", "atari"], "already sets optimizer_class"),
        (["--scheduler", "tcp://127.0.0.1:8786"], "give --backend dask too"),  # not run locally without a word
        # rl_zoo3 would raise a TypeError only once the first run has built its environments
        (
            ["--hyperparams", "learnin_starts:10"],
            "'learnin_starts': neither rl_zoo3 nor TD3 takes it; did you mean learning_starts",
        ),
        (["--hyperparams", "seed:3"], "'seed': rl_zoo3 sets it itself"),
        (["--algos", "sac", "ppo", "--hyperparams", "n_epochs:3"], "'n_epochs': neither rl_zoo3 nor SAC takes it"),
    ],
)
def test_misspelt_options_fail_with_a_message_before_any_run(
    options: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        status = main(["rl", *TINY, *options, "--output-dir", str(tmp_path / "rl")])
    except SystemExit as exit_:  # argparse's own usage errors
        status = exit_.code
    assert status == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "rl").exists()


def test_paired_differences_pair_runs_by_seed_not_by_position() -> None:
    """td-AmsGrad returns 1 more than t-Adam on each seed both ran; each misses a seed the other has."""
    base = {0: 10.0, 1: 200.0, 2: 35.0, 3: 120.0, 4: 60.0}
    rows = [("td-amsgrad", seed, base[seed] + 1.0) for seed in (0, 1, 2, 3)]
    rows += [("t-adam", seed, base[seed]) for seed in (0, 1, 2, 4)]
    finals = pd.DataFrame([{"algo": "sac", "env": "Env-v0", "variant": v, "seed": s, "return": r} for v, s, r in rows])
    row = improvement_table(finals, reps=200).iloc[0]
    assert row["paired_difference"] == pytest.approx(1.0)
    assert row["difference_ci_low"] == pytest.approx(1.0) and row["difference_ci_high"] == pytest.approx(1.0)
    assert row["higher_on_seeds"] == "3/3"


def test_replacement_rates_average_every_seed_where_their_records_do_not_line_up() -> None:
    from sb3_damsgrad.experiments.rl.results import mean_over_seeds

    # off-policy agents dump at episode ends, which differ from seed to seed
    rows = [(0, 100, 0.5), (0, 213, 0.3), (0, 336, 0.1), (1, 116, 0.9), (1, 218, 0.7), (1, 317, 0.5)]
    rates = pd.DataFrame(rows, columns=["seed", "timesteps", "rate"])
    mean = mean_over_seeds(rates)
    assert list(mean.index) == [116, 213, 218, 317]  # where both seeds have rates to interpolate between
    seed0_at_116 = 0.5 + (0.3 - 0.5) * 16 / 113
    assert mean[116] == pytest.approx((seed0_at_116 + 0.9) / 2)
    seed1_at_213 = 0.9 + (0.7 - 0.9) * 97 / 102
    assert mean[213] == pytest.approx((0.3 + seed1_at_213) / 2)
    aligned = pd.DataFrame([(0, 10, 0.2), (0, 20, 0.4), (1, 10, 0.6), (1, 20, 1.0)], columns=["seed", "timesteps", "rate"])
    pd.testing.assert_series_equal(mean_over_seeds(aligned), aligned.groupby("timesteps")["rate"].mean())


def test_a_failed_run_stops_the_grid_before_the_queued_runs_train(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:

    started = []
    beside = threading.Event()  # set when run 1 has started: with two workers, run 0 fails only then

    def execute(run: grid.Run, config: grid.RunConfig, path: Path) -> dict[str, object]:
        started.append(run.seed)
        if run.seed == 1:
            beside.set()
        if run.seed == 0:
            if jobs == 2:
                beside.wait(timeout=10)
            else:
                time.sleep(0.1)  # a run fails once the grid waits on it
            raise RuntimeError(f"run {run.seed} failed")
        time.sleep(0.5)
        return dict(seed=run.seed)

    monkeypatch.setattr(grid, "execute", execute)
    runs = grid.plan(["td3"], ["InvertedPendulumBulletEnv-v0"], [parse_variant("td-amsgrad")], [0, 1, 2, 3, 4])
    config = grid.RunConfig(tmp_path, steps=200, eval_freq=100)
    for jobs, expected in ((1, [0]), (2, [0, 1])):  # with two workers, run 1 began beside run 0
        started.clear()
        beside.clear()
        with pytest.raises(RuntimeError, match="run 0 failed"):
            list(grid._local_backend([(run, tmp_path / "td3.yml") for run in runs], config, jobs=jobs))
        assert sorted(started) == expected


def test_report_statistics_on_hand_made_scores() -> None:
    """Final scores, means, IQMs, P(improvement) and the paired differences against values worked
    out by hand, on runs that miss different seeds, a tie, and rows in no particular order."""
    from sb3_damsgrad.experiments.rl.results import final_scores, score_table

    td = {0: 100.0, 1: 250.0, 2: 40.0, 3: 90.0, 4: 300.0}
    adam = {0: 100.0, 2: 60.0, 3: 80.0, 4: 200.0, 5: 20.0}  # lacks seed 1, has seed 5
    rows = [(v, s, t, r) for v, finals in (("td-amsgrad", td), ("t-adam", adam)) for s, f in finals.items()
            for t, r in ((1000, -1.0), (2000, f))]  # fmt: skip
    curves = pd.DataFrame(rows, columns=["variant", "seed", "timesteps", "return"]).assign(algo="sac", env="Env-v0")
    finals = final_scores(curves.sample(frac=1.0, random_state=0))  # the last evaluation, whatever the rows' order
    by_run = finals.set_index(["variant", "seed"])["return"].to_dict()
    assert by_run == {**{("td-amsgrad", s): f for s, f in td.items()}, **{("t-adam", s): f for s, f in adam.items()}}

    infos = [{"algo": "sac", "env": "Env-v0", "variant": v, "beta3": b, "optimizer_updates": 10}
             for v, b in (("td-amsgrad", 0.99999), ("t-adam", 0.999))]  # fmt: skip
    scores = score_table(finals, infos, reps=200).set_index("variant")
    assert scores.loc["td-amsgrad", "mean"] == pytest.approx(156.0)
    assert scores.loc["td-amsgrad", "iqm"] == pytest.approx((90 + 100 + 250) / 3)  # the middle three of five
    assert scores.loc["t-adam", "iqm"] == pytest.approx((60 + 80 + 100) / 3)
    assert scores.loc["t-adam", "1/(1-beta3)"] == pytest.approx(1000)
    # each CI is its own aggregate's stratified bootstrap, as rliable gives it for these scores
    from rliable import metrics

    from sb3_damsgrad.experiments.common.stats import interval_estimates

    by_variant = {v: g["return"].to_numpy()[:, None] for v, g in finals.groupby("variant")}
    for name, aggregate in (("mean", metrics.aggregate_mean), ("iqm", metrics.aggregate_iqm)):
        _, intervals = interval_estimates(by_variant, lambda x, f=aggregate: np.array([f(x)]), 200, 0)
        for variant, interval in intervals.items():
            row = scores.loc[variant]
            assert (row[f"{name}_ci_low"], row[f"{name}_ci_high"]) == pytest.approx(tuple(interval[:, 0]))
            assert row[f"{name}_ci_low"] <= row[name] <= row[f"{name}_ci_high"]

    table = improvement_table(finals, reps=200)
    row = table.iloc[0]
    # of the 25 (td, t-adam) pairs td is higher in 17 and ties in 1 (100 = 100), which counts half
    assert row["comparison"] == "td-amsgrad > t-adam" and row["probability"] == pytest.approx(17.5 / 25)
    assert row["ci_low"] <= row["probability"] <= row["ci_high"] and row["ci_low"] < row["ci_high"]
    # seeds both have: 0, 2, 3, 4, with differences 0, -20, 10, 100; higher (strictly) on 3 and 4
    assert row["paired_difference"] == pytest.approx(22.5) and row["higher_on_seeds"] == "2/4"
    assert row["difference_ci_low"] < 22.5 < row["difference_ci_high"]
    pd.testing.assert_frame_equal(improvement_table(finals.sample(frac=1.0, random_state=1), reps=200), table)


def test_rates_dumped_twice_at_one_step_keep_the_later_record(tmp_path: Path) -> None:
    """The callback's dump at training end may share the step of the evaluation's last dump; the
    later record there (by wall time, whatever the order in the file) covers both windows (PPO's
    last training is in it alone)."""
    from torch.utils.tensorboard import SummaryWriter

    run = grid.Run("sac", "InvertedPendulumBulletEnv-v0", parse_variant("td-amsgrad"), 0)
    config = grid.RunConfig(tmp_path, steps=320, eval_freq=64)
    folder = run.folder(config)
    writer = SummaryWriter(str(folder / "tb" / "SAC_1"))
    # rates exact in float32; the last two written out of wall-time order
    for wall_time, step, rate in [(1000.0, 128, 0.5), (1001.0, 192, 0.25), (1003.0, 320, 0.875), (1002.0, 320, 0.375)]:
        writer.add_scalar("damsgrad/critic_replacement_rate", rate, step, walltime=wall_time)
    writer.add_scalar("damsgrad/critic/qf0.weight_replacement_rate", 0.1, 128, walltime=1000.0)  # per layer: left out
    writer.close()
    (folder / "run.json").write_text("{}")
    rates = results.load_replacement_rates(config, [run])
    assert rates[["optimizer", "timesteps", "rate"]].values.tolist() == [
        ["critic", 128, 0.5],
        ["critic", 192, 0.25],
        ["critic", 320, 0.875],
    ]


def test_a_run_with_a_nan_return_is_left_out_by_name() -> None:
    """A NaN would blank its variant's statistics and drop its evaluation from every variant's curve."""

    rows = [
        ("sac", "Env-v0", v, s, t, float(s + t / 1000))
        for v in ("td-amsgrad", "t-adam")
        for s in range(3)
        for t in (1000, 2000)
    ]
    curves = pd.DataFrame(rows, columns=["algo", "env", "variant", "seed", "timesteps", "return"])
    curves.loc[(curves["variant"] == "td-amsgrad") & (curves["seed"] == 2) & (curves["timesteps"] == 2000), "return"] = float(
        "nan"
    )
    rates = pd.DataFrame(
        [("sac", "Env-v0", v, s, "critic", 1000, 0.5) for v in ("td-amsgrad", "t-adam") for s in range(3)],
        columns=["algo", "env", "variant", "seed", "optimizer", "timesteps", "rate"],
    )
    with pytest.warns(UserWarning, match="sac Env-v0 td-amsgrad seed 2"):
        kept, kept_rates, names = results._without_nan_runs(curves, rates)
    assert names == "sac Env-v0 td-amsgrad seed 2" and len(kept) == len(curves) - 2
    # the replacement-rate panel leaves the run out too, as the report says
    assert len(kept_rates) == len(rates) - 1 and list(kept_rates.columns) == list(rates.columns)
    assert not ((kept_rates["variant"] == "td-amsgrad") & (kept_rates["seed"] == 2)).any()
    frames, matrices = results._score_matrix(kept)
    assert list(frames) == [1000, 2000] and matrices["td-amsgrad"].shape == (2, 2) and matrices["t-adam"].shape == (3, 2)
    assert results._without_nan_runs(kept, kept_rates)[2] == ""


def test_runs_skipped_after_a_failure_are_not_handed_on(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Skipped runs may complete before the failed one; the caller gets the failure, not a ``None``
    (``run_all`` reads each result's keys, and would hide the run's own error behind a TypeError)."""
    import concurrent.futures

    def execute(run: grid.Run, config: grid.RunConfig, path: Path) -> dict[str, object]:
        if run.seed == 0:
            raise RuntimeError("run 0 failed")
        return dict(seed=run.seed)

    monkeypatch.setattr(grid, "execute", execute)
    # every future done, then handed over last-submitted first: the skipped ones before the failure
    monkeypatch.setattr(grid, "as_completed", lambda futures: (concurrent.futures.wait(futures), list(reversed(futures)))[1])
    runs = grid.plan(["td3"], ["InvertedPendulumBulletEnv-v0"], [parse_variant("td-amsgrad")], [0, 1, 2, 3])
    config = grid.RunConfig(tmp_path, steps=200, eval_freq=100)
    handed: list[object] = []
    with pytest.raises(RuntimeError, match="run 0 failed"):
        handed.extend(grid._local_backend([(run, tmp_path / "td3.yml") for run in runs], config, jobs=1))
    assert handed == []


@pytest.mark.parametrize("with_nan", [True, False])
def test_the_report_names_a_run_left_out_for_nan_returns(tmp_path: Path, with_nan: bool) -> None:
    import warnings

    variants = [parse_variant("td-amsgrad"), parse_variant("t-adam")]
    runs = grid.plan(["sac"], ["Env-v0"], variants, [0, 1, 2])
    rows = [("sac", "Env-v0", v.name, s, t, float(s + t / 1000)) for v in variants for s in range(3) for t in (1000, 2000)]
    curves = pd.DataFrame(rows, columns=["algo", "env", "variant", "seed", "timesteps", "return"])
    if with_nan:  # both of the run's evaluations: it is named once
        curves.loc[(curves["variant"] == "td-amsgrad") & (curves["seed"] == 2), "return"] = float("nan")
    rates = pd.DataFrame(
        [("sac", "Env-v0", v.name, s, "critic", 1000, 0.5) for v in variants for s in range(3)],
        columns=["algo", "env", "variant", "seed", "optimizer", "timesteps", "rate"],
    )
    infos = [
        {
            "algo": "sac",
            "env": "Env-v0",
            "variant": v.name,
            "seed": s,
            "beta3": 0.999,
            "optimizer_updates": 10,
            "wall_time_s": 1.0,
        }
        for v in variants
        for s in range(3)
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        text = results.report(
            runs, grid.RunConfig(tmp_path, steps=2000, eval_freq=1000), infos, reps=50, results=(curves, rates)
        )
    finals = pd.read_csv(tmp_path / "final_scores.csv")
    runs_counted = pd.read_csv(tmp_path / "scores.csv").set_index("variant")["runs"].to_dict()
    assert "total training wall time 0.1 min" in text  # six runs of 1 s
    if with_nan:
        assert "Left out of the scores and curves, for NaN evaluation returns: sac Env-v0 td-amsgrad seed 2.\n" in text
        assert len(finals) == 5 and not finals["return"].isna().any()
        assert runs_counted == {"t-adam": 3, "td-amsgrad": 2}
    else:
        assert "Left out" not in text and len(finals) == 6 and runs_counted == {"t-adam": 3, "td-amsgrad": 3}


def test_report_only_rebuilds_a_grid_of_torch_adam_first(tmp_path: Path) -> None:
    """torch-adam's beta3 is an empty cell of runs.csv: --report-only rebuilds a grid of torch-adam
    alone, and keeps the columns where its runs come first. The report states the software and
    machine the runs recorded, not those of whoever writes it again."""
    import warnings

    config = grid.RunConfig(tmp_path, steps=2000, eval_freq=1000)
    for names in (["torch-adam"], ["torch-adam", "td-amsgrad"]):
        variants = [parse_variant(name) for name in names]
        runs = grid.plan(["sac", "sac"], ["Env-v0"], variants, [0, 1])  # a repeated name is one run
        assert len(runs) == 2 * len(variants)
        curves = pd.DataFrame(
            [("sac", "Env-v0", r.variant.name, r.seed, t, float(r.seed + t / 1000)) for r in runs for t in (1000, 2000)],
            columns=["algo", "env", "variant", "seed", "timesteps", "return"],
        )
        curves.loc[0, "return"] = 105.24500585765199  # pandas' default parser reads back 105.245005857652
        rates = pd.DataFrame(
            [("sac", "Env-v0", r.variant.name, r.seed, "critic", 1000, 0.5) for r in runs if r.variant.name != "torch-adam"],
            columns=["algo", "env", "variant", "seed", "optimizer", "timesteps", "rate"],
        )
        recorded = dict(wall_time_s=1.0, optimizer_updates=10, versions="torch 0.0", machine="a CPU")
        infos = [
            dict(algo="sac", env="Env-v0", seed=r.seed, variant=r.variant.name, beta3=r.variant.hyperparameters()[0],
                 args=grid.command(r, config, tmp_path / "sac.yml"), **recorded)
            for r in runs
        ]  # fmt: skip
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            text = results.report(runs, config, infos, reps=50, results=(curves, rates))
            written = {name: (tmp_path / name).read_bytes() for name in ("runs.csv", "scores.csv", "report.md")}
            saved = results.saved_results(runs, config)
            pd.testing.assert_frame_equal(saved[1], curves, check_exact=True)
            assert results.report(runs, config, saved[0], reps=50, results=saved[1:]) == text
        assert {name: (tmp_path / name).read_bytes() for name in written} == written
        assert "Versions: torch 0.0; a CPU.\n" in text


def test_the_dask_backend_without_dask_is_refused_before_any_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "dask" else find_spec(name, *a))
    assert main(["rl", *TINY, "--variants", "td-amsgrad", "--backend", "dask", "--output-dir", str(tmp_path / "rl")]) == 2
    assert 'pip install "sb3-damsgrad[distributed]"' in capsys.readouterr().err
    assert not (tmp_path / "rl").exists()


def test_returns_are_the_mean_over_evaluation_episodes(tmp_path: Path) -> None:

    config = grid.RunConfig(tmp_path, steps=2000, eval_freq=1000)
    run = grid.plan(["sac"], ["Env-v0"], [parse_variant("td-amsgrad")], [0])[0]
    logs = run.folder(config) / "logs" / "sac" / "Env-v0_1"
    logs.mkdir(parents=True)
    (run.folder(config) / "run.json").write_text("{}")
    np.savez(logs / "evaluations.npz", timesteps=np.array([1000, 2000]), results=np.array([[0.0, 0.0, 10.0], [1.0, 2.0, 6.0]]))
    curves = results.load_curves(config, [run])
    assert curves["timesteps"].tolist() == [1000, 2000]
    assert curves["return"].tolist() == pytest.approx([10 / 3, 3.0])  # not the median, 0 and 2


def test_the_figures_curves_are_iqms_across_seeds() -> None:

    returns = {"td-amsgrad": [0.0, 0.0, 0.0, 100.0], "t-adam": [1.0, 2.0, 3.0, 4.0]}
    curves = pd.DataFrame(
        [
            ("sac", "Env-v0", v, s, t, r + t / 1000)
            for v, rs in returns.items()
            for s, r in enumerate(rs)
            for t in (1000, 2000)
        ],
        columns=["algo", "env", "variant", "seed", "timesteps", "return"],
    )
    frames, points, intervals = results.curve_iqms(curves, reps=200)
    assert list(frames) == [1000, 2000]
    # the IQM of four runs is the mean of the middle two (the mean of the td-amsgrad runs is 26 and 27)
    np.testing.assert_allclose(points["td-amsgrad"], [1.0, 2.0])
    np.testing.assert_allclose(points["t-adam"], [3.5, 4.5])
    assert intervals["t-adam"].shape == (2, 2) and (intervals["t-adam"][0] <= points["t-adam"]).all()
    assert (points["t-adam"] <= intervals["t-adam"][1]).all()
