"""examples/lpt_d4rl.py end to end in a tiny configuration: table, checkpoint, plots, resume, bad input."""
import contextlib
import importlib.util
import io
import json
import re
import shlex
import shutil

import pytest
import torch
from _examples import ROOT, load_example
from torchrl_lpt.serialization import safe_load

pytest.importorskip("gymnasium_robotics")

example = load_example("lpt_d4rl")
HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None


def tiny_args(root, out, *extra):
    args = ["--dataset", "maze2d-umaze", "--dataset-steps", "1500", "--ref-episodes", "2", "--root", str(root),
            "--out", str(out), "--steps", "4", "--eval-episodes", "2", "--n-envs", "2", "--logger", "csv",
            "hidden=16", "n_heads=2", "latent_dim=8", "batch_size=4", "max_episode_steps=20",
            "dt.train_steps=3", "dt.hidden=16", "dt.n_layers=1", "bc.train_steps=3", "bc.hidden=16", *extra]
    args += ["--baseline", "bc"]
    if HAS_TRANSFORMERS:
        args += ["--baseline", "dt", "--baseline", "dt-rtg"]
    return args


def no_baselines(args):
    """``args`` without its ``--baseline NAME`` pairs."""
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a == "--baseline":
            skip = True
        else:
            out.append(a)
    return out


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


def test_diagnostics_cli_plans_from_the_chain_or_from_noise(smoke, capsys):
    from torchrl_lpt.diagnostics import main as diagnose

    root, out, _ = smoke
    ckpt = [str(out / "seed0" / "checkpoint.pt"), "--root", str(root), "--n-traj", "4", "--json"]
    figures = {}
    for init in ("chain", "noise"):
        assert diagnose(ckpt + [f"plan_init={init}"]) == 0
        figures[init] = json.loads(capsys.readouterr().out)
    # the posterior figures are drawn before the plan and agree; the plans start elsewhere and do not
    assert figures["chain"]["info_gain"] == figures["noise"]["info_gain"]
    assert figures["chain"]["plan_z0_norm"] != figures["noise"]["plan_z0_norm"]
    assert diagnose(ckpt + ["plan_init=best"]) == 2
    assert "LPTConfig.plan_init='best' is invalid" in capsys.readouterr().err
    # the trained model's fields are the checkpoint's: only how it plans is overridden
    assert diagnose(ckpt + ["hidden=8"]) == 2
    assert "'hidden' is set by the trained model" in capsys.readouterr().err


def test_plan_init_posteriors_plans_from_the_posteriors_near_the_target(smoke, tmp_path, monkeypatch, capsys):
    """``plan_init=posteriors``: the example hands the actors a bank of posteriors of the trajectories near the
    target; the diagnostics CLI's ``plan_init=posteriors plan_bank=chains`` with no step plans a stored chain
    of a trajectory near the target."""
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.diagnostics import main as diagnose
    from torchrl_lpt.factory import chain_bank, training_split

    root, out, _ = smoke
    path = out / "seed0" / "checkpoint.pt"
    state = safe_load(path)
    train, _ = training_split(TrajectoryDataset.from_minari(state["spec"]["source"], root=str(root)),
                              int(state["spec"]["n_traj"]))
    bank = chain_bank(state["chains"], train.returns)
    k = state["config"]["plan_bank_k"]
    assert diagnose([str(path), "--root", str(root), "--n-traj", "4", "--json", "plan_init=posteriors",
                     "plan_bank=chains", "plan_langevin_steps=0"]) == 0
    figures = json.loads(capsys.readouterr().out)
    nearest = torch.argsort((bank[1] - figures["target_return"]).abs())[:k]
    norms = bank[0][nearest].flatten(1).norm(dim=-1)
    assert float(norms.min()) - 1e-4 <= figures["plan_z0_norm"] <= float(norms.max()) + 1e-4
    assert diagnose([str(path), "--root", str(root), "plan_init=posteriors", "plan_bank=stored"]) == 2
    assert "LPTConfig.plan_bank='stored' is invalid" in capsys.readouterr().err
    # plan_bank_start_k=1, no step: each top trajectory's plan is one of the k stored chains nearest the target
    assert diagnose([str(path), "--root", str(root), "--n-traj", "4", "--json", "plan_init=posteriors",
                     "plan_bank=chains", "plan_bank_k=2", "plan_bank_start_k=1", "plan_langevin_steps=0"]) == 0
    near = json.loads(capsys.readouterr().out)
    two = bank[0][torch.argsort((bank[1] - near["target_return"]).abs())[:2]].flatten(1).norm(dim=-1)
    assert float(two.min()) - 1e-4 <= near["plan_z0_norm"] <= float(two.max()) + 1e-4
    assert diagnose([str(path), "--root", str(root), "plan_init=chain", "plan_bank_start_k=1"]) == 2
    assert "needs plan_init=posteriors" in capsys.readouterr().err
    # the example, trained with plan_init=posteriors: the actors get a bank of the trajectories near the target
    made = []
    from torchrl_lpt import diagnostics as diagnostics_module, factory

    real = factory.make_actor

    def spy(*args, **kw):
        made.append(kw)
        return real(*args, **kw)

    monkeypatch.setattr(factory, "make_actor", spy)  # the example imports it when it runs
    with contextlib.redirect_stdout(io.StringIO()):
        result = example.main(no_baselines(tiny_args(root, tmp_path / "run", "plan_init=posteriors", "plan_bank_k=3")))
    final = made[-1]
    assert final["init_chain"] is None
    # fresh posteriors (the default plan_bank) of the 3 trajectories nearest the target (data_max: the best 3)
    assert sorted(final["plan_bank"][1].tolist()) == pytest.approx(sorted(train.returns.float().tolist())[-3:])
    assert set(result["per_seed"][0]["scores"]) >= {"LPT", "LPT-EI"}
    made.clear()
    with contextlib.redirect_stdout(io.StringIO()):
        result2 = example.main(no_baselines(tiny_args(root, tmp_path / "run2", "plan_init=posteriors", "plan_bank=chains",
                                                      "plan_langevin_steps=0")))
    # no planning Langevin step: w plays no part, so LPT-EI is not reported, and the table says which planner ran
    assert set(result2["per_seed"][0]["scores"]) == {"LPT"}
    assert "no Langevin steps: the start is the plan" in (tmp_path / "run2" / "results.md").read_text()
    assert "Planner: plans start from the best training trajectory's chain" in (out / "results.md").read_text()
    chains = safe_load(tmp_path / "run2" / "seed0" / "checkpoint.pt")["chains"]
    valid = chains["z0_chain_valid"].bool()
    assert torch.equal(made[-1]["plan_bank"][0], chains["z0_chain"][valid])  # plan_bank=chains: the stored chains
    # plan_bank_start_k: the bank carries each trajectory's first observation, and the actors draw near the start
    made.clear()
    diagnosed, real_diagnose = [], diagnostics_module.diagnose_dataset

    def diagnose_spy(*args, **kw):
        diagnosed.append(kw)
        return real_diagnose(*args, **kw)

    monkeypatch.setattr(diagnostics_module, "diagnose_dataset", diagnose_spy)
    with contextlib.redirect_stdout(io.StringIO()):
        example.main(no_baselines(tiny_args(root, tmp_path / "run3", "plan_init=posteriors", "plan_bank_k=3",
                                            "plan_bank_start_k=2")))
    assert diagnosed and all(kw["plan_bank_start_k"] == 2 and len(kw["plan_bank"]) == 3 for kw in diagnosed)
    z0, returns, first = made[-1]["plan_bank"]
    from torchrl_lpt.checkpoint import load_checkpoint
    from torchrl_lpt.factory import make_actor as product_make_actor
    from torchrl_lpt.factory import nearest_return_rows

    rows = nearest_return_rows(train.returns, [float(train.returns.max())], 3)  # the target: data_max
    assert torch.equal(returns, train.returns.float()[rows])
    assert torch.equal(first, train.data["observation"][rows, 0])
    loss3, cfg3, _ = load_checkpoint(tmp_path / "run3" / "seed0" / "checkpoint.pt")
    assert cfg3.plan_bank_start_k == 2
    actor = product_make_actor(loss3, cfg3, target_return=float(returns.max()), plan_bank=made[-1]["plan_bank"])
    assert actor.plan_bank_start_k == 2 and torch.equal(actor.bank_obs, first)


def test_diagnostics_cli_sets_the_planning_sampler(smoke, capsys):
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.diagnostics import main as diagnose
    from torchrl_lpt.factory import best_chain, training_split

    root, out, _ = smoke
    path = out / "seed0" / "checkpoint.pt"
    ckpt = [str(path), "--root", str(root), "--n-traj", "4", "--json", "plan_init=chain"]
    # no Langevin step from the chain: the plan is the best training trajectory's stored chain itself
    assert diagnose(ckpt + ["plan_langevin_steps=0"]) == 0
    still = json.loads(capsys.readouterr().out)
    state = safe_load(path)
    data = TrajectoryDataset.from_minari(state["spec"]["source"], root=str(root))
    train, _ = training_split(data, int(state["spec"]["n_traj"]))
    chain = best_chain(state["chains"], train.returns)
    assert still["plan_z0_norm"] == pytest.approx(float(chain.flatten().norm()), rel=1e-5)
    # the step size reaches the sampler (another plan) and nothing else (the same posterior figures)
    figures = {}
    for size in (None, "0.0045"):
        assert diagnose(ckpt + ([f"plan_step_size={size}"] if size else [])) == 0
        figures[size] = json.loads(capsys.readouterr().out)
    assert len({still["plan_z0_norm"], figures[None]["plan_z0_norm"], figures["0.0045"]["plan_z0_norm"]}) == 3
    assert still["info_gain"] == figures[None]["info_gain"] == figures["0.0045"]["info_gain"]
    for bad, msg in ((["plan_langevin_steps=-1"], "LPTConfig.plan_langevin_steps=-1 is invalid: expected >= 0"),
                     (["plan_step_size=0"], "LPTConfig.plan_step_size=0.0 is invalid: expected > 0")):
        assert diagnose(ckpt + bad) == 2
        assert msg in capsys.readouterr().err


def test_target_sweep_plans_for_each_target_and_keeps_each_episode(smoke, tmp_path, capsys):
    sweep = load_example("target_sweep", "experiments")
    root, out, _ = smoke
    ckpt = [str(out / "seed0" / "checkpoint.pt"), "--root", str(root)]
    with pytest.raises(SystemExit):
        sweep.main(ckpt + ["plan_langevin_steps=-1"])
    assert "LPTConfig.plan_langevin_steps=-1 is invalid" in capsys.readouterr().err
    # 0 steps from the chain: every plan is the best training trajectory's chain, whatever the target
    sweep.main(ckpt + ["--targets", "0", "data_max", "--weights", "1", "--episodes", "2", "plan_langevin_steps=0",
                       "plan_init=chain", "--out", str(tmp_path / "still.json")])
    still = json.loads((tmp_path / "still.json").read_text())
    assert still["plan_langevin_steps"] == 0
    assert still["rows"][0]["plan_z0_norm"] == still["rows"][1]["plan_z0_norm"]
    assert still["rows"][0]["plan_return_pred"] == pytest.approx(still["rows"][1]["plan_return_pred"])
    sweep.main(ckpt + ["--targets", "0", "data_max", "--weights", "1", "3", "--episodes", "2",
                       "--out", str(tmp_path / "sweep.json")])
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    state = safe_load(out / "seed0" / "checkpoint.pt")
    assert [(r["target"], r["w"]) for r in rows] == [("0", 1.0), ("0", 3.0), ("data_max", 1.0), ("data_max", 3.0)]
    assert rows[0]["y"] == 0 and rows[2]["y"] > 0
    for r in rows:
        assert len(r["returns"]) == 2 and len(r["successes"]) == 2  # per episode, for paired comparisons
        assert r["success"] == pytest.approx(sum(r["successes"]) / 2)
        assert abs(r["return_mean"] - sum(r["returns"]) / 2) < 1e-6
    assert state["step"] == 4  # the sweep only reads the checkpoint
    # plan_init=posteriors, 0 steps: each plan is a fresh posterior of a trajectory near its target
    from torchrl_lpt.checkpoint import load_checkpoint
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.factory import posterior_bank, training_split

    sweep.main(ckpt + ["--targets", "data_max", "--weights", "1", "--episodes", "2", "plan_langevin_steps=0",
                       "plan_init=posteriors", "--out", str(tmp_path / "post.json")])
    row = json.loads((tmp_path / "post.json").read_text())["rows"][0]
    loss, cfg, _ = load_checkpoint(out / "seed0" / "checkpoint.pt")
    train, _ = training_split(TrajectoryDataset.from_minari(state["spec"]["source"], root=str(root)),
                              int(state["spec"]["n_traj"]))
    bank = posterior_bank(loss.eval(), train, [row["y"]], cfg.plan_bank_k)
    norms = bank[0].flatten(1).norm(dim=1)
    assert float(norms.min()) - 1e-4 <= row["plan_z0_norm"] <= float(norms.max()) + 1e-4
    # the same 64 draws from that bank (the sweep plans 64 after seeding 0): the same mean norm
    from dataclasses import replace

    from torchrl_lpt.factory import make_actor

    actor = make_actor(loss, replace(cfg, plan_init="posteriors", plan_langevin_steps=0), target_return=row["y"],
                       plan_bank=bank)
    torch.manual_seed(0)
    z0, _ = actor.plan(64)
    assert all(any(torch.equal(p, b) for b in bank[0]) for p in z0)
    assert row["plan_z0_norm"] == pytest.approx(float(z0.flatten(1).norm(dim=1).mean()), rel=1e-6)
    # plan_bank_start_k=1: each episode plays the posterior of the trajectory, among the k nearest y, that started
    # nearest its own start (the bank's first observations travel with it)
    sweep.main(ckpt + ["--targets", "data_max", "--weights", "1", "--episodes", "2", "plan_langevin_steps=0",
                       "plan_init=posteriors", "plan_bank_k=3", "plan_bank_start_k=1",
                       "--out", str(tmp_path / "near.json")])
    near = json.loads((tmp_path / "near.json").read_text())
    assert (near["plan_init"], near["plan_bank_k"], near["plan_bank_start_k"]) == ("posteriors", 3, 1)
    for bad, msg in ((["plan_bank_start_k=-1"], "plan_bank_start_k=-1 is invalid"),
                     (["plan_init=chain", "plan_bank_start_k=2"], "needs plan_init=posteriors"),
                     (["n_layers=2"], "'n_layers' is set by the trained model")):
        with pytest.raises(SystemExit):
            sweep.main(ckpt + ["--episodes", "1"] + bad)
        assert msg in capsys.readouterr().err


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
    with pytest.raises(ValueError, match="target return must be finite, got nan"):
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
    assert "did you mean 'maze2d-umaze'?" in err and "Generators: connect-four" in err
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


def test_posterior_plans_play_the_posteriors_of_the_trajectories_nearest_each_target(smoke, tmp_path, capsys):
    plans = load_example("posterior_plans", "experiments")
    contrast = load_example("sweep_contrast", "experiments")
    from torchrl_lpt.checkpoint import load_checkpoint
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.factory import training_split

    root, out, _ = smoke
    path = out / "seed0" / "checkpoint.pt"
    for bad, msg in ((["plan_bank_k=0"], "plan_bank_k=0 is invalid"), (["plan_bank_k=100000"], "is more than the"),
                     (["--targets", "q2"], "--targets q2")):
        with pytest.raises(SystemExit):
            plans.main([str(path), "--root", str(root), "--episodes", "2"] + bad)
        assert msg in capsys.readouterr().err
    plans.main([str(path), "--root", str(root), "--targets", "0", "data_max", "plan_bank_k=3", "--episodes", "2",
                "--out", str(tmp_path / "post.json")])
    rows = json.loads((tmp_path / "post.json").read_text())["rows"]
    loss, cfg, state = load_checkpoint(path)
    data = TrajectoryDataset.from_minari(state["spec"]["source"], root=str(root))
    train, _ = training_split(data, int(state["spec"]["n_traj"]))
    returns = sorted(train.returns.float().tolist())
    assert [r["target"] for r in rows] == ["0", "data_max"] and all(len(r["returns"]) == 2 for r in rows)
    # the bank of each target: the k returns nearest it (for the best return, the k best)
    assert sorted(rows[1]["bank_returns"]) == pytest.approx(returns[-3:])
    assert max(abs(r) for r in rows[0]["bank_returns"]) <= sorted(abs(r) for r in returns)[2] + 1e-6
    # sweep_contrast reads the rows (no weight, like DT's) and pairs the two targets by episode
    res = contrast.contrast([tmp_path / "post.json"], ("data_max", 1.0), ("0", 1.0))
    assert res["policy"] == "lpt-posteriors" and len(res["per_seed"]) == 1
    # the fresh bank: posteriors of those k trajectories (30 steps from noise, the final model)
    bank, bank_returns = plans.posterior_bank(loss.eval(), train, float(max(returns)), 3)
    assert bank.shape == (3, *loss.latent_shape) and sorted(bank_returns.tolist()) == pytest.approx(returns[-3:])
    # plan_bank=chains: the product's plan_init='posteriors' (the stored chains), the same nearest returns
    plans.main([str(path), "--root", str(root), "--targets", "data_max", "plan_bank_k=3", "--episodes", "2",
                "plan_bank=chains", "plan_langevin_steps=2", "--out", str(tmp_path / "chains.json")])
    stored = json.loads((tmp_path / "chains.json").read_text())
    assert stored["bank"] == "chains" and stored["plan_steps"] == 2
    valid = state["chains"]["z0_chain_valid"].bool()
    top3 = sorted(train.returns[valid].float().tolist())[-3:]
    assert sorted(stored["rows"][0]["bank_returns"]) == pytest.approx(top3)
    with pytest.raises(SystemExit):
        plans.main([str(path), "--root", str(root), "plan_langevin_steps=-1"])
    assert "plan_langevin_steps=-1 is invalid" in capsys.readouterr().err
    # plan_bank_start_k: the product's plan_bank_start_k (the actor's tests check the draw)
    plans.main([str(path), "--root", str(root), "--targets", "data_max", "plan_bank_k=3", "plan_bank_start_k=2",
                "--episodes", "2", "--out", str(tmp_path / "near.json")])
    assert json.loads((tmp_path / "near.json").read_text())["near_start"] == 2
    with pytest.raises(SystemExit):
        plans.main([str(path), "--root", str(root), "plan_bank_start_k=2", "plan_bank=chains"])
    assert "plan_bank_start_k=2 needs plan_bank=fresh" in capsys.readouterr().err
