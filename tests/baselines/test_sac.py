"""The SAC behaviour-policy trainer: it learns, it resumes the same run, snapshots and export."""
from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_lpt.generators import sac
from torchrl_lpt.generators.sac import SACConfig, export, load_snapshot, read_eval_log, train
from torchrl_lpt.serialization import safe_load


def quiet(_):
    pass


def pendulum_cfg(**kw) -> SACConfig:
    """200-step episodes and 200-frame batches: every checkpoint falls on an episode boundary."""
    base = dict(env_id="Pendulum-v1", total_steps=800, init_random_steps=200, frames_per_batch=200, eval_every=400,
                eval_episodes=2, hidden=(32, 32), batch_size=64, buffer_size=5000, lr=1e-3, updates_per_step=0.25)
    base.update(kw)
    return SACConfig(**base)


@pytest.mark.slow  # ~15 s of CPU, 30 s of wall on the shared machine
def test_eval_return_rises_on_inverted_pendulum(tmp_path):
    cfg = SACConfig(env_id="InvertedPendulum-v5", total_steps=1000, init_random_steps=500, frames_per_batch=250,
                    eval_every=500, eval_episodes=5, eval_max_steps=200, hidden=(64, 64), lr=1e-3, batch_size=128,
                    buffer_size=10_000)
    summary = train(cfg, tmp_path / "run", progress=False, log=quiet)
    rows = read_eval_log(tmp_path / "run")
    assert [r["env_steps"] for r in rows] == [0, 500, 1000]
    # updates start once the 500 warm-up steps are in the buffer: 250 per 250-step batch after that
    assert [r["updates"] for r in rows] == [0, 250, 750] and summary["updates"] == 750
    first, last = rows[0]["eval_return"], rows[-1]["eval_return"]
    assert first < 15  # the untrained policy drops the pole within a few steps
    assert last >= 2 * first + 10, [r["eval_return"] for r in rows]
    assert summary["medium"] is None and summary["stopped"] == "budget"  # no D4RL reference for this env


def _final_state(out):
    state = safe_load(out / "checkpoint.pt")
    rows = [{k: r[k] for k in ("env_steps", "updates", "eval_return", "train_return", "loss_qvalue")}
            for r in read_eval_log(out)]
    return state, rows


def test_resume_continues_the_same_run_step_for_step(tmp_path):
    whole = tmp_path / "whole"
    train(pendulum_cfg(), whole, progress=False, log=quiet)
    split = tmp_path / "split"
    first = train(pendulum_cfg(total_steps=400), split, progress=False, log=quiet)
    assert first["env_steps"] == 400
    with pytest.raises(FileExistsError, match="resume"):
        train(pendulum_cfg(), split, progress=False, log=quiet)
    with pytest.raises(ValueError, match="lr"):
        train(pendulum_cfg(lr=3e-4), split, resume=True, progress=False, log=quiet)
    second = train(pendulum_cfg(), split, resume=True, progress=False, log=quiet)
    assert (second["env_steps"], second["updates"]) == (800, 200)  # 50 updates after each 200-step batch

    (a, rows_a), (b, rows_b) = _final_state(whole), _final_state(split)
    assert len(rows_a) == 3
    np.testing.assert_equal(rows_a, rows_b)  # same evaluations, training returns and losses at every row (NaN == NaN)
    assert a["counters"]["env_steps"] == b["counters"]["env_steps"] == 800
    assert a["collector"]["frames"] == b["collector"]["frames"] == 800
    for k, v in a["loss"].items():
        assert torch.equal(v, b["loss"][k]), k
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    # the buffer is saved as plain data (a nested dict of tensors), no TensorDict to unpickle
    da, db = (TensorDict(s["buffer"]["data"]).auto_batch_size_(batch_dims=1) for s in (a, b))
    assert da.shape == db.shape == (800,) and (da == db).all()


def test_resume_restores_the_saved_state_exactly(tmp_path):
    out = tmp_path / "run"
    train(pendulum_cfg(total_steps=400), out, progress=False, log=quiet)
    saved = safe_load(out / "checkpoint.pt")
    # a resume with no budget left rebuilds everything from the checkpoint and stops at once
    summary = train(pendulum_cfg(total_steps=400), out, resume=True, progress=False, log=quiet)
    assert summary["env_steps"] == 400 and summary["stopped"] == "budget"
    assert len(read_eval_log(out)) == 2 and saved["buffer"]["writer"]["_cursor"] == 400
    assert saved["episode"] == 2  # two 200-step episodes done: the third is the one under way


def test_sigterm_checkpoints_at_the_batch_end_and_stops(tmp_path):
    out = tmp_path / "run"

    def log(message):  # the evaluation at step 400 sends the signal
        if "steps 400 " in message:
            os.kill(os.getpid(), signal.SIGTERM)

    summary = train(pendulum_cfg(), out, progress=False, log=log)
    assert summary["stopped"] == "signal" and summary["env_steps"] == 400
    state = safe_load(out / "checkpoint.pt")
    assert state["counters"]["env_steps"] == 400
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is removed again


def test_snapshots_are_compact_and_rebuild_the_evaluated_actor(tmp_path):
    out = tmp_path / "run"
    train(pendulum_cfg(total_steps=400, medium_return=-1e9), out, progress=False, log=quiet)
    rows = read_eval_log(out)
    # medium = the first snapshot reaching medium_return, and training stops there
    medium = json.loads((out / "medium.json").read_text())
    assert medium["snapshot"] == rows[0]["snapshot"] == "step_0000000.pt" and medium["env_steps"] == 0
    assert len(rows) == 1
    actor, snap = load_snapshot(out / "snapshots" / rows[0]["snapshot"])
    assert all(v.dtype == torch.float16 for v in snap["weights"].values())
    assert (out / "snapshots" / rows[0]["snapshot"]).stat().st_size < 20_000
    assert snap["eval_return"] == pytest.approx(rows[0]["eval_return"])
    # the rebuilt actor evaluates to the logged return (the evaluation ran the rounded weights)
    returns = sac._evaluate_snapshot(snap, pendulum_cfg(), 0)
    assert returns.mean() == pytest.approx(rows[0]["eval_return"], rel=1e-6)
    obs = torch.zeros(4, 3)
    from tensordict import TensorDict

    action = actor(TensorDict({"observation": obs}, [4]))["action"]
    assert action.shape == (4, 1) and bool((action.abs() <= 2).all())


def test_export_ships_the_series_up_to_medium(tmp_path):
    out = tmp_path / "run"
    train(pendulum_cfg(total_steps=800, medium_return=1e9), out, progress=False, log=quiet)  # never reaches it
    with pytest.raises(FileNotFoundError, match="not reached medium"):
        export(out, tmp_path / "policies")
    with pytest.raises(ValueError, match="step_0000300.pt"):
        export(out, tmp_path / "policies", medium="step_0000300.pt")
    dest = export(out, tmp_path / "policies", medium="step_0000800.pt", max_snapshots=2)
    index = json.loads((dest / "index.json").read_text())
    assert [s["env_steps"] for s in index["snapshots"]] == [0, 800]  # first and medium always kept
    assert index["medium"] == "step_0000800.pt" and index["medium_env_steps"] == 800
    assert index["init_random_steps"] == 200 and index["sac_config"]["env_id"] == "Pendulum-v1"
    assert sorted(p.name for p in dest.iterdir()) == ["index.json", "step_0000000.pt", "step_0000800.pt"]
    # medium at 400 ships the series up to 400 only
    dest = export(out, tmp_path / "policies", medium="step_0000400.pt", max_snapshots=None)
    assert [s["file"] for s in json.loads((dest / "index.json").read_text())["snapshots"]] == [
        "step_0000000.pt", "step_0000400.pt"]


def test_a_packed_run_has_no_buffer_and_goes_on_elsewhere(tmp_path):
    run = tmp_path / "run"
    train(pendulum_cfg(total_steps=800, eval_every=200), run, progress=False, log=quiet)
    full = safe_load(run / "checkpoint.pt")
    assert full["buffer"]["data"] is not None
    packed = sac.pack(run, tmp_path / "packed", snapshots=2)
    state = safe_load(packed / "checkpoint.pt")
    assert state["buffer"] is None and state["counters"] == full["counters"]
    def same(a, b):
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, (list, tuple)):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
        return torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b

    assert same(state["loss"], full["loss"]) and same(state["optim"], full["optim"])  # networks, optimisers
    assert not same(state["loss"], safe_load(run / "snapshots" / "step_0000000.pt")["weights"])
    assert sorted(p.name for p in (packed / "snapshots").iterdir()) == ["step_0000000.pt", "step_0000800.pt"]
    assert (packed / "checkpoint.pt").stat().st_size < (run / "checkpoint.pt").stat().st_size
    elsewhere = tmp_path / "elsewhere"  # another machine: the packed folder, copied
    import shutil
    shutil.copytree(packed, elsewhere)
    said = []
    summary = train(pendulum_cfg(total_steps=1200, eval_every=200), elsewhere, resume=True, progress=False,
                    log=said.append)
    assert any("no replay buffer" in m for m in said)
    rows = read_eval_log(elsewhere)
    assert [r["env_steps"] for r in rows] == [0, 200, 400, 600, 800, 1000, 1200]  # the log goes on
    assert summary["env_steps"] == 1200 and summary["updates"] == full["counters"]["updates"] + 100
    assert len(safe_load(elsewhere / "checkpoint.pt")["buffer"]["data"]["observation"]) == 400  # refilled
    # export ships from the snapshots the folder has, the medium among them
    dest = export(elsewhere, tmp_path / "policies", medium="step_0001200.pt", max_snapshots=None)
    files = [s["file"] for s in json.loads((dest / "index.json").read_text())["snapshots"]]
    assert files == ["step_0000000.pt", "step_0000800.pt", "step_0001000.pt", "step_0001200.pt"]
    with pytest.raises(FileNotFoundError, match="step_0000400.pt"):
        export(elsewhere, tmp_path / "policies", medium="step_0000400.pt")
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        sac.pack(tmp_path / "nothing", tmp_path / "x")


@pytest.mark.parametrize("bad, match", [
    (dict(env_id="NoSuchEnv-v0"), "NoSuchEnv-v0"),
    (dict(eval_every=300), "eval_every"),
    (dict(total_steps=0), "total_steps"),
    (dict(gamma=1.5), "gamma"),
])
def test_bad_config_is_refused_before_any_work(tmp_path, bad, match):
    with pytest.raises(ValueError, match=match):
        train(pendulum_cfg(**bad), tmp_path / "run", progress=False, log=quiet)
    assert not (tmp_path / "run").exists()


def test_medium_return_is_a_third_of_d4rl_expert():
    assert sac.medium_return("Hopper-v5") == pytest.approx(3234.3 / 3)
    assert sac.medium_return("Walker2d-v5") == pytest.approx(4592.3 / 3)
    assert sac.medium_return("HalfCheetah-v5") == pytest.approx(12135.0 / 3)
    assert sac.medium_return("Pendulum-v1") is None


def test_cli_refuses_an_existing_run_without_resume(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    torch.save({}, out / "checkpoint.pt")
    assert sac.main(["--env", "Pendulum-v1", "--out", str(out), "--frames-per-batch", "200",
                     "--init-random-steps", "200", "--eval-every", "400", "--steps", "400", "--no-progress"]) == 2
    assert "--resume" in capsys.readouterr().err
