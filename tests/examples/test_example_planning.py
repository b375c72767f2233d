"""The planning tools on a checkpoint of examples/lpt_d4rl.py's tiny run: the diagnostics CLI's plan starts and
sampler, ``plan_init=posteriors`` in the example, the target sweep and the posterior-plan study.

Its own file (the job's outputs: test_example.py) so that pytest-xdist's two workers share the example's tests."""
import contextlib
import io
import json

import pytest
import torch
from _examples import load_example, no_baselines, tiny_args
from torchrl_lpt.serialization import safe_load

pytest.importorskip("gymnasium_robotics")

example = load_example("lpt_d4rl")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """``(root, out, None)``: the tiny run with no baseline -- these tests read its checkpoint and table only."""
    root, out = tmp_path_factory.mktemp("minari"), tmp_path_factory.mktemp("run")
    with contextlib.redirect_stdout(io.StringIO()):
        example.main(no_baselines(tiny_args(root, out, "--no-plots")))
    return root, out, None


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


def _nearest_norms(bank, y, k):
    """``||z0||`` of the bank rows whose returns are among the ``k`` nearest ``y``, ties included (returns are
    often equal: which of the tied rows a draw takes is the planner's choice)."""
    distance = (bank[1] - y).abs()
    return bank[0][distance <= distance.sort().values[min(k, len(distance)) - 1]].flatten(1).norm(dim=-1)


def test_plan_init_posteriors_plans_from_the_posteriors_near_the_target(smoke, tmp_path, monkeypatch, capsys):
    """``plan_init=posteriors``: the example hands the actors a bank of posteriors of the trajectories near the
    target; the diagnostics CLI's ``plan_init=posteriors plan_bank=chains`` with no step plans a stored chain
    of a trajectory near the target."""
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.diagnostics import main as diagnose
    from torchrl_lpt.factory import training_split
    from torchrl_lpt.planning import PlanBank

    root, out, _ = smoke
    path = out / "seed0" / "checkpoint.pt"
    state = safe_load(path)
    train, _ = training_split(TrajectoryDataset.from_minari(state["spec"]["source"], root=str(root)),
                              int(state["spec"]["n_traj"]))
    bank = PlanBank.from_chains(state["chains"], train.returns)
    bank = (bank.z0, bank.returns)
    k = state["config"]["plan_bank_k"]
    assert diagnose([str(path), "--root", str(root), "--n-traj", "4", "--json", "plan_init=posteriors",
                     "plan_bank=chains", "plan_langevin_steps=0"]) == 0
    figures = json.loads(capsys.readouterr().out)
    norms = _nearest_norms(bank, figures["target_return"], k)
    assert float(norms.min()) - 1e-4 <= figures["plan_z0_norm"] <= float(norms.max()) + 1e-4
    assert diagnose([str(path), "--root", str(root), "plan_init=posteriors", "plan_bank=stored"]) == 2
    assert "LPTConfig.plan_bank='stored' is invalid" in capsys.readouterr().err
    # plan_bank_start_k=1, no step: each top trajectory's plan is one of the k stored chains nearest the target
    assert diagnose([str(path), "--root", str(root), "--n-traj", "4", "--json", "plan_init=posteriors",
                     "plan_bank=chains", "plan_bank_k=2", "plan_bank_start_k=1", "plan_langevin_steps=0"]) == 0
    near = json.loads(capsys.readouterr().out)
    two = _nearest_norms(bank, near["target_return"], 2)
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
    final = made[-1]["plan_start"]
    assert final.init == "posteriors" and final.chain is None and final.k == 3
    # fresh posteriors (the default plan_bank) of the 3 trajectories nearest the target (data_max: the best 3)
    assert sorted(final.bank.returns.tolist()) == pytest.approx(sorted(train.returns.float().tolist())[-3:])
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
    assert torch.equal(made[-1]["plan_start"].bank.z0, chains["z0_chain"][valid])  # plan_bank=chains: the stored chains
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
    assert diagnosed and all(kw["plan_start"].start_k == 2 and kw["plan_start"].bank.first_obs is not None
                             for kw in diagnosed)
    start = made[-1]["plan_start"]
    returns, first = start.bank.returns, start.bank.first_obs
    from torchrl_lpt.checkpoint import load_checkpoint
    from torchrl_lpt.factory import make_actor as product_make_actor
    from torchrl_lpt.planning import nearest_return_rows

    rows = nearest_return_rows(train.returns, [float(train.returns.max())], 3)  # the target: data_max
    assert torch.equal(returns, train.returns.float()[rows])
    assert torch.equal(first, train.data["observation"][rows, 0])
    loss3, cfg3, _ = load_checkpoint(tmp_path / "run3" / "seed0" / "checkpoint.pt")
    assert cfg3.plan_bank_start_k == 2
    actor = product_make_actor(loss3, cfg3, target_return=float(returns.max()), plan_start=start)
    assert actor.plan_start.start_k == 2 and torch.equal(actor.plan_start.bank.first_obs, first)


def test_diagnostics_cli_sets_the_planning_sampler(smoke, capsys):
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.diagnostics import main as diagnose
    from torchrl_lpt.factory import training_split
    from torchrl_lpt.planning import best_chain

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
    from torchrl_lpt.factory import training_split
    from torchrl_lpt.planning import PlanBank, PlanStart

    sweep.main(ckpt + ["--targets", "data_max", "--weights", "1", "--episodes", "2", "plan_langevin_steps=0",
                       "plan_init=posteriors", "--out", str(tmp_path / "post.json")])
    row = json.loads((tmp_path / "post.json").read_text())["rows"][0]
    loss, cfg, _ = load_checkpoint(out / "seed0" / "checkpoint.pt")
    train, _ = training_split(TrajectoryDataset.from_minari(state["spec"]["source"], root=str(root)),
                              int(state["spec"]["n_traj"]))
    bank = PlanBank.infer(loss.eval(), train, [row["y"]], cfg.plan_bank_k)
    norms = bank.z0.flatten(1).norm(dim=1)
    assert float(norms.min()) - 1e-4 <= row["plan_z0_norm"] <= float(norms.max()) + 1e-4
    # the same 64 draws from that bank (the sweep plans 64 after seeding 0): the same mean norm
    from dataclasses import replace

    from torchrl_lpt.factory import make_actor

    actor = make_actor(loss, replace(cfg, plan_langevin_steps=0), target_return=row["y"],
                       plan_start=PlanStart(bank=bank, k=cfg.plan_bank_k))
    torch.manual_seed(0)
    z0, _ = actor.plan(64)
    assert all(any(torch.equal(p, b) for b in bank.z0) for p in z0)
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
    bank = plans.PlanBank.infer(loss.eval(), train, float(max(returns)), 3)
    assert bank.z0.shape == (3, *loss.latent_shape) and sorted(bank.returns.tolist()) == pytest.approx(returns[-3:])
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
