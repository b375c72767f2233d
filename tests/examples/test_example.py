"""examples/lpt_d4rl.py end to end in a tiny configuration: table, checkpoint, plots, resume, bad input.

The planning tools on its checkpoint (diagnostics CLI, sweeps, plan banks): test_example_planning.py,
a file of its own so that the two halves run on two pytest-xdist workers."""
import contextlib
import io
import json
import re
import shlex
import shutil

import pytest
import torch
from _examples import HAS_TRANSFORMERS, ROOT, load_example, no_baselines, tiny_args
from torchrl_lpt.serialization import safe_load

pytest.importorskip("gymnasium_robotics")

example = load_example("lpt_d4rl")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root, out = tmp_path_factory.mktemp("minari"), tmp_path_factory.mktemp("run")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        result = example.main(tiny_args(root, out, "--eval-every", "2"))
    return root, out, result | {"printed": printed.getvalue()}


def test_smoke_run_writes_table_checkpoint_and_plots(smoke):
    root, out, result = smoke
    history = result["per_seed"][0]["result"].history
    periodic = [h for h in history if "diag/info_gain" in h]
    assert periodic and periodic[0]["step"] == 2  # --eval-every 2: the plan diagnostics are logged as training goes
    table = (out / "results.md").read_text()
    assert "| LPT |" in table and "| LPT-EI |" in table and "normalized score" in table
    payload = json.loads((out / "results.json").read_text())
    assert set(payload["aggregate"]) >= {"LPT", "LPT-EI"}
    assert payload["guidance_weight_ei"] > 1
    if HAS_TRANSFORMERS:
        assert "| DT-final |" in table and "| DT-RTG |" in table
    assert "| BC |" in table and (out / "seed0" / "bc.pt").is_file()
    state = safe_load(out / "seed0" / "checkpoint.pt")
    assert state["step"] == 4
    assert {"model", "optimizer", "scheduler", "chains", "spec", "config"} <= set(state)
    assert state["chains"]["z0_chain"].shape[1:] == (4, 8) and state["chains"]["z0_chain_valid"].any()
    assert state["spec"]["obs_dim"] == 8 and state["spec"]["action_dim"] == 2
    for png in ("seed0/learning_curve.png", "maze_trajectories.png", "latent_tsne.png"):
        assert (out / png).stat().st_size > 1000, png
    assert list((out / "seed0").rglob("*.csv"))  # CSVLogger scalars
    assert "Plan information gain" in table
    warning = result["per_seed"][0]["guidance_warning"]  # the one printed after training is the table's
    assert (warning is None) == ("**Warning (seed 0, LPT-EI):**" not in table)
    assert warning is None or warning in table
    diag = payload["per_seed"]["0"]["diagnostics"]["LPT"]
    assert diag["n_traj"] >= 2 and all(v == v for v in diag.values())  # held-out trajectories, no NaN


def test_diagnostics_cli_reads_the_run(smoke, capsys):
    from torchrl_lpt.diagnostics import main as diagnose

    root, out, _ = smoke
    assert diagnose([str(out / "seed0" / "checkpoint.pt"), "--root", str(root), "--n-traj", "4", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert {"info_gain", "chain_distance_ratio", "plan_gain_top", "energy_end"} <= set(figures)
    assert diagnose([str(out / "missing.pt"), "--root", str(root)]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_diagnostics_cli_and_the_job_report_the_same_figures(smoke, capsys):
    """The CLI recomputes the job's figures from the checkpoint: same held-out split, weights, sampler, seed."""
    from torchrl_lpt.diagnostics import main as diagnose

    root, out, result = smoke
    assert diagnose([str(out / "seed0" / "checkpoint.pt"), "--root", str(root), "--json"]) == 0
    cli_figures = json.loads(capsys.readouterr().out)
    job_figures = json.loads((out / "results.json").read_text())["per_seed"]["0"]["diagnostics"]["LPT"]
    assert cli_figures.keys() == job_figures.keys()
    for key, value in job_figures.items():
        assert cli_figures[key] == pytest.approx(value, abs=1e-6, nan_ok=True), key
    assert diagnose([str(out / "seed0" / "checkpoint.pt"), "--root", str(root), "--n-traj", "4"]) == 0
    text = capsys.readouterr().out
    assert "plan diagnostics on held-out trajectories (" in text and "that the run left out of training" in text
    assert "info_gain = " in text and "the generator ignores z" in text  # each figure explained
    assert f"{out / 'seed0' / 'checkpoint.pt'}" in text and "training data" not in text
    assert "held-out trajectories" in result["printed"]  # the job labels the same split alike


def test_the_run_ends_with_a_plain_summary(smoke):
    _, _, result = smoke
    summary = result["summary"]
    assert result["printed"].rstrip().endswith(summary)  # the last thing printed
    lines = summary.splitlines()
    assert lines[0] == "What this run found:"
    assert re.fullmatch(r"- Score: LPT scores -?\d+\.\d \(one seed\) on a scale where 0 is a random policy and "
                        r"100 is the waypoint controller that generated the data\. .*", lines[1])
    assert re.fullmatch(r"- Success: LPT reaches the goal in \d+% of its 2 evaluation episodes\.", lines[2])
    assert re.match(r"- Plan: the generator (uses|ignores) its plan z", lines[3])
    assert lines[4].startswith("- Against the baselines: the best in this table is ")
    assert "r(U(z))" not in summary and "||z0||" not in summary and "energy" not in summary  # no internal terms
    assert "r(U(z))" not in result["printed"]  # the detailed figures are behind --verbose (and in results.json)


def test_verbose_explains_each_diagnostic_once(smoke, tmp_path):
    root, _, _ = smoke
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        example.main(no_baselines(tiny_args(root, tmp_path / "run", "--no-plots", "--verbose")))
    text = printed.getvalue()
    from torchrl_lpt.diagnostics import EXPLAINED

    assert all(text.count(f"  {name} = ") == 1 for name in EXPLAINED) and "docs/model.md" in text


def test_the_preset_line_says_which_field_matched(smoke):
    _, _, result = smoke
    assert ("preset maze2d-umaze: picked because the dataset id 'torchrl_lpt/maze2d-umaze-v0' contains "
            "'maze2d-umaze' (choose another with --preset NAME)") in result["printed"]


@pytest.mark.skipif(not HAS_TRANSFORMERS, reason="the DT baseline needs transformers")
def test_target_sweep_plays_the_saved_dt_with_its_token_at_each_target(smoke, tmp_path, capsys):
    sweep = load_example("target_sweep", "experiments")
    root, out, _ = smoke
    ckpt = [str(out / "seed0" / "checkpoint.pt"), "--root", str(root)]
    for extra, expected in ((["--weights", "1"], "--policy dt has none"),
                            (["plan_langevin_steps=3"], "plan_langevin_steps=3 set how LPT plans"),
                            (["--dt-file", str(tmp_path / "x.pt")], "no DT baseline file"),
                            (["--targets", "0", "q1.5"], "--targets q1.5: a quantile target qF needs F in [0, 1]")):
        with pytest.raises(SystemExit):
            sweep.main(ckpt + ["--policy", "dt", *extra])
        assert expected in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(ckpt + ["--dt-file", str(out / "seed0" / "dt.pt")])
    assert "--dt-file needs --policy dt" in capsys.readouterr().err
    sweep.main(ckpt + ["--policy", "dt", "--targets", "0", "data_max", "--episodes", "2",
                       "--out", str(tmp_path / "dt.json")])
    saved = json.loads((tmp_path / "dt.json").read_text())
    assert saved["policy"] == "dt"
    assert [(r["target"], r["w"], r["plan_return_pred"]) for r in saved["rows"]] == [("0", None, None),
                                                                                    ("data_max", None, None)]
    # data_max is the example's default target: the DT of the table played the same token
    assert saved["rows"][0]["y"] == 0
    assert saved["rows"][1]["y"] == json.loads((out / "results.json").read_text())["target_return"]
    for r in saved["rows"]:
        assert len(r["returns"]) == 2 and len(r["successes"]) == 2


def test_resume_continues_from_the_checkpoint_step(smoke, tmp_path, capsys):
    root, out, _ = smoke
    run = tmp_path / "run"
    shutil.copytree(out, run)
    args = no_baselines(tiny_args(root, run, "--resume"))
    args[args.index("--steps") + 1] = "6"
    example.main(args + ["--no-plots"])
    assert "resumed from" in capsys.readouterr().out
    assert safe_load(run / "seed0" / "checkpoint.pt")["step"] == 6


def test_zero_steps_leave_lpt_untrained_and_the_table_says_so(smoke, tmp_path):
    # --steps 0 (a baseline-only run, docs/example.md) trains nothing, and the budget line must say 0, not the default
    root, _, _ = smoke
    args = no_baselines(tiny_args(root, tmp_path / "run"))
    args[args.index("--steps") + 1] = "0"
    example.main(args + ["--no-plots"])
    assert safe_load(tmp_path / "run" / "seed0" / "checkpoint.pt")["step"] == 0
    assert json.loads((tmp_path / "run" / "results.json").read_text())["train_steps"] == 0
    assert "LPT 0 x 4 trajectories" in (tmp_path / "run" / "results.md").read_text()


def test_resume_refuses_a_checkpoint_of_another_spec(smoke, tmp_path):
    from torchrl_lpt.presets import get_preset
    from torchrl_lpt.data import Episode, TrajectoryDataset
    from torchrl_lpt.train import train

    root, _, _ = smoke
    episodes = [Episode(torch.randn(5, 3).numpy(), torch.rand(5, 1).numpy(), torch.rand(5).double().numpy())
                for _ in range(4)]
    other = TrajectoryDataset.from_episodes(episodes, source="toy-3d")
    cfg = get_preset("maze2d-umaze", hidden=16, n_heads=2, latent_dim=8, batch_size=2)
    train(other, cfg, steps=1, checkpoint=tmp_path / "seed0" / "checkpoint.pt", progress=False)
    with pytest.raises(ValueError, match=r"observation/action spec.*obs_dim: checkpoint .* has 3, the dataset has 8"):
        example.main(no_baselines(tiny_args(root, tmp_path, "--resume", "--no-plots")))


def test_resume_refuses_another_architecture(smoke, tmp_path):
    root, out, _ = smoke
    run = tmp_path / "run"
    shutil.copytree(out, run)
    args = no_baselines(tiny_args(root, run, "--resume", "--no-plots"))
    with pytest.raises(ValueError, match="another model architecture than the config: hidden: checkpoint 16, config 32"
                       r".*override the config with the checkpoint's: hidden=16\)"):
        example.main([a if a != "hidden=16" else "hidden=32" for a in args])


@pytest.mark.parametrize("dataset, profile, extra, layers", [
    ("torchrl_lpt/maze2d-umaze-v0", "small", [], 2),         # the paper's 1 layer, raised to SMALL_DT's depth
    ("torchrl_lpt/maze2d-umaze-stitch-v0", "small", [], 2),
    ("torchrl_lpt/maze2d-umaze-v0", "small", ["n_layers=1"], 1),  # an explicit override wins
    ("torchrl_lpt/maze2d-umaze-v0", "paper", [], 1),          # the paper profile keeps the table's depth
    ("torchrl_lpt/maze2d-medium-v0", "small", [], 3),         # deeper presets are left as they are
])
def test_small_profile_generator_is_at_least_as_deep_as_its_dt(dataset, profile, extra, layers):
    args = example.parse_args(["--dataset", dataset, "--profile", profile, "--baseline", "dt", *extra])
    cfg, baselines = example.make_config(args, dataset)
    assert cfg.n_layers == layers
    if profile == "small":
        assert cfg.hidden == example.SMALL["hidden"]  # the rest of the profile still applies
        if not extra:
            assert baselines["dt"].n_layers <= cfg.n_layers


def test_unknown_preset_and_nan_target_are_refused(smoke, tmp_path):
    root, _, _ = smoke
    with pytest.raises(KeyError, match="unknown preset 'nope'; expected one of"):
        example.main(tiny_args(root, tmp_path, "--preset", "nope"))
    with pytest.raises(ValueError, match="target return y must be finite, got \\[nan\\]"):
        example.main(tiny_args(root, tmp_path, "--target-return", "nan"))
    with pytest.raises(KeyError, match="unknown LPTConfig field 'hiddn'"):
        example.main(tiny_args(root, tmp_path, "hiddn=3"))


def test_table_says_what_the_scores_mean_and_one_clock(smoke):
    _, out, result = smoke
    table = (out / "results.md").read_text()
    assert "0 is a random policy, 100 is the waypoint controller that generated the data (ref_min" in table
    assert "a small CPU budget gives small scores" in table and "4 gradient steps, small profile" in table
    assert "| LPT | " in table and " ± n/a |" in table and " ± 0.0 " not in table  # one seed: no spread
    payload = json.loads((out / "results.json").read_text())
    assert f"wall time {payload['wall_time_s']:.0f}s (data to figures" in result["printed"]
    assert payload["figures_time_s"] > 0 and "t-SNE" in result["printed"] and "--no-plots skips" in result["printed"]


@pytest.mark.parametrize("bad, expected", [
    (["--seeds", "-1"], "--seeds must be distinct integers >= 0"), (["--seeds", "0", "0"], "--seeds must be distinct"),
    (["--n-envs", "0"], "--n-envs must be >= 1, got 0"), (["--eval-episodes", "0"], "--eval-episodes must be >= 1"),
    (["--steps", "-1"], "--steps must be >= 0"), (["--dataset-steps", "0"], "--dataset-steps must be >= 1"),
    (["--threads", "0"], "--threads must be >= 1"), (["--resume", "--force"], "pass one of them"),
])
def test_bad_arguments_fail_before_any_work(tmp_path, capsys, bad, expected):
    with pytest.raises(SystemExit) as stop:  # before: --seeds -1 trained 250 steps, then a gymnasium traceback
        example.main(tiny_args(tmp_path / "minari", tmp_path / "run", *bad))
    assert stop.value.code == 2 and expected in capsys.readouterr().err
    assert not (tmp_path / "minari").exists() and not (tmp_path / "run").exists()


def test_dataset_preset_and_target_errors_come_before_any_work(tmp_path, capsys):
    root, out = tmp_path / "minari", tmp_path / "run"
    assert example.cli(["--dataset", "maze2d-typo", "--root", str(root), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: Minari dataset 'maze2d-typo' not found") and err.count("\n") == 1
    assert "did you mean 'maze2d-umaze'?" in err
    generators = err.split("Generators: ", 1)[1].split(" (", 1)[0].split(", ")  # every generator, sorted
    assert generators == sorted(generators) and {"antmaze-umaze", "connect-four", "maze2d-umaze"} <= set(generators)
    with pytest.raises(KeyError, match="unknown LPTConfig field 'hiddn'"):
        example.main(tiny_args(root, out, "hiddn=3"))
    with pytest.raises(ValueError, match="target return 'high' is not a number"):
        example.main(tiny_args(root, out, "--target-return", "high"))
    assert not root.exists() and not out.exists()  # nothing generated, no run folder


def test_extreme_target_is_refused_before_training(smoke, tmp_path):
    root, _, _ = smoke
    with pytest.raises(ValueError, match=r"--target-return 1e\+06 is far outside the returns of .* plans for "
                                         r"targets in \[-10000, 10000\] only"):
        example.main(tiny_args(root, tmp_path / "run", "--target-return", "1e6"))
    assert not (tmp_path / "run").exists()  # refused before the run folder is made


def test_a_finished_run_is_not_overwritten_without_force(smoke, tmp_path, capsys):
    root, out, _ = smoke
    run = tmp_path / "run"
    shutil.copytree(out, run)
    ckpt = run / "seed0" / "checkpoint.pt"
    stamp = ckpt.stat().st_mtime_ns
    args = no_baselines(tiny_args(root, run, "--no-plots"))
    with pytest.raises(FileExistsError, match=r"already holds a run \(results.md, results.json, .*seed0\); "
                                              r"pass --resume to continue it, --force"):
        example.main(args)
    assert ckpt.stat().st_mtime_ns == stamp
    csv_rows = {p.name: len(p.read_text().splitlines()) for p in (out / "seed0").rglob("*.csv")}
    example.main(args + ["--force"])  # fresh logs, no figures of the old run beside the new table
    assert "--force: deleted the previous run" in capsys.readouterr().out
    fresh = {p.name: len(p.read_text().splitlines()) for p in (run / "seed0").rglob("*.csv")}
    # the smoke run also evaluated (--eval-every 2): compare the series both runs log
    assert fresh and all(fresh[k] == csv_rows[k] for k in fresh), (fresh, csv_rows)
    assert not (run / "latent_tsne.png").exists() and not (run / "seed0" / "dt.pt").exists()
    assert safe_load(ckpt)["step"] == 4


def test_ctrl_c_prints_the_exact_resume_command(smoke, tmp_path, capsys, monkeypatch):
    root, _, _ = smoke
    argv = tiny_args(root, tmp_path / "run", "--no-plots")

    def interrupted(seed, *a, **k):
        raise KeyboardInterrupt(f"training interrupted after step 2 of 4; checkpoint saved to {tmp_path}")

    monkeypatch.setattr(example, "run_seed", interrupted)
    assert example.cli(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted (training interrupted after step 2 of 4; checkpoint saved to" in err
    assert err.strip().endswith("python examples/lpt_d4rl.py --resume " + shlex.join(argv))


@pytest.mark.slow
def test_ctrl_c_in_a_real_run_saves_a_checkpoint(smoke, tmp_path):
    """A terminal's Ctrl-C (SIGINT) in the middle of training: exit 130, a checkpoint, the resume command."""
    import os
    import signal
    import subprocess
    import sys
    import time

    root, _, _ = smoke
    argv = no_baselines(tiny_args(root, tmp_path / "run", "--no-plots"))
    argv[argv.index("--steps") + 1] = "100000"
    repo = str(ROOT)  # this checkout's package, not an installed one
    proc = subprocess.Popen([sys.executable, "-u", "examples/lpt_d4rl.py", *argv], cwd=repo, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=repo))
    try:
        while not proc.stdout.readline().startswith("preset "):  # printed just before training starts
            assert proc.poll() is None, proc.stderr.read()
        time.sleep(5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Continue with:\n  python examples/lpt_d4rl.py --resume " in err and "Traceback" not in err
    step = safe_load(tmp_path / "run" / "seed0" / "checkpoint.pt")["step"]
    assert 0 < step < 100000 and f"interrupted after step {step} of 100000" in err


@pytest.mark.slow
def test_default_run_finishes(tmp_path):
    """The no-argument run (maze2d-umaze, small profile) end to end; minutes on a CPU."""
    result = example.main(["--root", str(tmp_path / "minari"), "--out", str(tmp_path / "run")])
    assert "| LPT |" in result["table"]


@pytest.mark.parametrize("rewards, expected", [
    ("dense", [("bc", "BC", "dense"), ("cql", "CQL", "dense"), ("dt-rtg", "DT-RTG", "dense")]),
    ("delayed", [("bc", "BC", "dense"), ("cql", "CQL (delayed)", "delayed"),
                 ("dt-rtg", "DT-RTG (delayed)", "delayed")]),
    ("both", [("bc", "BC", "dense"), ("cql", "CQL", "dense"), ("cql", "CQL (delayed)", "delayed"),
              ("dt-rtg", "DT-RTG", "dense"), ("dt-rtg", "DT-RTG (delayed)", "delayed")]),
])
def test_rewards_flag_gives_reward_based_baselines_the_delayed_data(rewards, expected):
    from _two_mode import two_mode_dataset
    ds = two_mode_dataset(n_traj=6, horizon=4)
    cfgs = {"bc": "bc-cfg", "cql": "cql-cfg", "dt-rtg": "dt-cfg"}
    runs = list(example.baseline_runs(cfgs, ds, rewards))
    assert [(n, label, data.reward_mode) for n, _, label, data in runs] == expected
    for name, cfg, label, data in runs:
        assert cfg == cfgs[name]
        assert torch.equal(data.returns, ds.returns)  # the final return (LPT's, DT-final's view) never changes
        if data.reward_mode == "delayed":  # the whole return sits on the last step
            last = data.data["reward"][torch.arange(len(ds)), ds.lengths - 1]
            assert torch.equal(last, ds.returns) and torch.equal(data.data["reward"].sum(1), ds.returns)
    # the listing without data (the table's budgets) has the same labels
    assert [r[2] for r in example.baseline_runs(cfgs, None, rewards)] == [e[1] for e in expected]


def test_rewards_flag_without_a_reward_based_baseline_is_refused(tmp_path, capsys):
    args = no_baselines(tiny_args(tmp_path / "minari", tmp_path / "run", "--rewards", "delayed")) + ["--baseline", "dt"]
    with pytest.raises(SystemExit) as stop:
        example.main(args)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "--rewards delayed changes only what the reward-based baselines" in err
    assert not (tmp_path / "minari").exists()


def _torchrun(argv, *, timeout):
    import os
    import subprocess
    import sys

    repo = str(ROOT)  # this checkout's package, not an installed one
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "examples/lpt_d4rl.py", *argv], cwd=repo, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=repo))


@pytest.mark.slow  # two torchrun processes (~50 s of CPU); the DDP maths run by default in tests/core/test_distributed.py
def test_two_ranks_train_one_model_and_rank_0_alone_writes_the_run(smoke, tmp_path):
    root, _, _ = smoke
    run = tmp_path / "run"
    proc = _torchrun(no_baselines(tiny_args(root, run, "--no-plots")), timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("| LPT |") == 1 and "(2 ranks of 2)" in proc.stdout  # one table, from rank 0
    state = safe_load(run / "seed0" / "checkpoint.pt")
    assert state["step"] == 4 and state["extra"]["world_size"] == 2
    owners = {int(i) % 2 for i in state["chains"]["z0_chain_valid"].nonzero().flatten()}
    assert owners == {0, 1}  # chains of both ranks' shards
    assert json.loads((run / "results.json").read_text())["per_seed"]["0"]["LPT"]["returns"]


@pytest.mark.slow
def test_default_run_finishes_with_two_ranks(tmp_path):
    """``torchrun --nproc_per_node 2 examples/lpt_d4rl.py``: the default job, data-parallel; minutes on a CPU."""
    proc = _torchrun(["--root", str(tmp_path / "minari"), "--out", str(tmp_path / "run"), "--no-plots"], timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| LPT |" in (tmp_path / "run" / "results.md").read_text()


def test_resume_command_under_torchrun_relaunches_torchrun(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert example.resume_command(["--out", "runs/x", "--force"]) == \
        "torchrun --nproc_per_node 2 examples/lpt_d4rl.py --resume --out runs/x"
    monkeypatch.delenv("WORLD_SIZE")
    assert example.resume_command(["--out", "runs/x"]).startswith("python examples/lpt_d4rl.py --resume")
