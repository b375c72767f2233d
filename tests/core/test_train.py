"""train(): data it refuses, checkpoints that survive kill -9 and Ctrl-C, truncated or foreign checkpoint files."""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_lpt.presets import get_preset
from torchrl_lpt.data import Episode, TrajectoryDataset
from torchrl_lpt.checkpoint import load_checkpoint, read_checkpoint
from torchrl_lpt.train import train

ROOT = Path(__file__).resolve().parents[2]
CFG = get_preset("maze2d-umaze", hidden=16, n_heads=2, latent_dim=8, batch_size=2, langevin_steps=2, prior="mlp")


def toy(lengths=(5, 6, 7, 8), returns=None, seed=0) -> TrajectoryDataset:
    """Trajectories of 3-d observations and 2-d actions; step rewards sum to ``returns`` (default: distinct)."""
    rng = np.random.default_rng(seed)
    returns = np.arange(len(lengths), dtype=np.float64) if returns is None else np.asarray(returns, np.float64)
    episodes = []
    for n, y in zip(lengths, returns):
        reward = np.zeros(n)
        reward[-1] = y
        episodes.append(Episode(rng.normal(size=(n, 3)).astype(np.float32),
                                rng.uniform(-1, 1, (n, 2)).astype(np.float32), reward))
    return TrajectoryDataset.from_episodes(episodes, source="toy")


# ------------------------------------------------------------------ data train() refuses or accepts
def test_constant_returns_are_refused_before_any_work(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    with pytest.raises(ValueError, match="every one of the 4 trajectories has return 3; LPT learns plans from"):
        train(toy(returns=[3, 3, 3, 3]), CFG, steps=2, checkpoint=ckpt, progress=False)
    assert not ckpt.exists()


def test_trajectories_shorter_than_the_context_train():
    # K = 32 steps; these are 1-3 steps long: the window covers the whole trajectory, nothing to refuse
    result = train(toy(lengths=(1, 2, 3)), CFG, steps=2, progress=False)
    assert CFG.context_length > 3 and np.isfinite(result.history[-1]["train/loss_action"])


# ------------------------------------------------------------------ broken checkpoint files
def test_truncated_or_foreign_checkpoint_is_a_clear_error(tmp_path):
    ds, ckpt = toy(), tmp_path / "checkpoint.pt"
    train(ds, CFG, steps=2, checkpoint=ckpt, progress=False)
    whole = ckpt.read_bytes()
    ckpt.write_bytes(whole[: len(whole) // 2])  # a copy cut short
    for load in (lambda: train(ds, CFG, steps=4, checkpoint=ckpt, resume=True, progress=False),
                 lambda: load_checkpoint(ckpt)):
        with pytest.raises(ValueError, match=rf"checkpoint {ckpt} cannot be read .*truncated or not a torch"):
            load()
    torch.save({"weights": torch.zeros(2)}, ckpt)  # somebody else's file
    with pytest.raises(ValueError, match=r"is not a torchrl_lpt training checkpoint: it lacks \['model', 'spec'"):
        train(ds, CFG, steps=4, checkpoint=ckpt, resume=True, progress=False)
    torch.save(torch.zeros(2), ckpt)
    with pytest.raises(ValueError, match="it holds a Tensor"):
        load_checkpoint(ckpt)


# ------------------------------------------------------------------ interrupted runs
def _params(loss) -> dict:
    return {k: v.clone() for k, v in loss.state_dict().items()}


@pytest.fixture
def sigint_as_in_a_terminal():
    """Python's own Ctrl-C handler, whatever launched pytest: a shell's background job (``cmd &``,
    ``nohup``) starts with SIGINT ignored, and then training rightly leaves the signal alone."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_saves_a_checkpoint_and_resume_matches_an_uninterrupted_run(tmp_path, sigint_as_in_a_terminal):
    ds = toy()
    kw = dict(steps=6, seed=1, eval_every=1, checkpoint_every=100, progress=False)
    straight = train(ds, CFG, eval_fn=lambda step, loss, chains: {}, **kw)

    def ctrl_c_at_step_3(step, loss, chains):
        time.sleep(0.05)  # training time that the checkpoint must carry over
        if step == 3:
            signal.raise_signal(signal.SIGINT)  # as a terminal's Ctrl-C: lands in the middle of the run
        return {}

    ckpt = tmp_path / "checkpoint.pt"
    with pytest.raises(KeyboardInterrupt, match=f"interrupted after step 3 of 6; checkpoint saved to {ckpt}"):
        train(ds, CFG, checkpoint=ckpt, eval_fn=ctrl_c_at_step_3, **kw)
    assert read_checkpoint(ckpt)["step"] == 3
    time_before = read_checkpoint(ckpt)["extra"]["train_time_s"]
    assert time_before >= 0.15  # three steps' evaluations of 0.05 s
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
    resumed = train(ds, CFG, checkpoint=ckpt, resume=True, eval_fn=lambda step, loss, chains: {}, **kw)
    assert resumed.wall_time > time_before  # the training time is summed over the runs, not restarted
    # the final checkpoint and the result report one figure, however long the write took
    assert read_checkpoint(ckpt)["extra"]["train_time_s"] == resumed.wall_time
    a, b = _params(straight.loss), _params(resumed.loss)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    torch.testing.assert_close(straight.chains()["z0_chain"], resumed.chains()["z0_chain"], rtol=0, atol=0)


def test_sigterm_saves_a_checkpoint_as_ctrl_c_does(tmp_path):
    """``kill PID`` (SIGTERM, what schedulers send) stops after the step in progress, saved, and says which signal."""
    from torchrl_lpt.train import TrainingInterrupted

    previous = signal.signal(signal.SIGTERM, signal.SIG_DFL)  # as in a fresh process
    try:
        def kill_at_step_2(step, loss, chains):
            if step == 2:
                signal.raise_signal(signal.SIGTERM)
            return {}

        ckpt = tmp_path / "checkpoint.pt"
        with pytest.raises(TrainingInterrupted, match="interrupted after step 2 of 6; checkpoint saved") as stop:
            train(toy(), CFG, steps=6, eval_every=1, checkpoint=ckpt, eval_fn=kill_at_step_2, progress=False)
        assert stop.value.signum == signal.SIGTERM and isinstance(stop.value, KeyboardInterrupt)
        assert read_checkpoint(ckpt)["step"] == 2 and read_checkpoint(ckpt)["extra"]["seed"] == 0
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handler restored
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_an_ignored_sigint_stays_ignored(tmp_path):
    """A job started in the background (SIGINT ignored) is not made interruptible by training."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        seen = []
        train(toy(), CFG, steps=2, eval_every=1, progress=False, checkpoint=tmp_path / "c.pt",
              eval_fn=lambda step, loss, chains: seen.append(signal.getsignal(signal.SIGINT)) or {})
        assert seen == [signal.SIG_IGN, signal.SIG_IGN]
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


KILLED_WRITER = textwrap.dedent("""
    import io, os, sys, time
    import torch
    torch.set_num_threads(1)
    sys.path.insert(0, {tests!r})
    from test_train import CFG, toy
    from torchrl_lpt.train import train

    ckpt = sys.argv[1]
    train(toy(), CFG, steps=2, checkpoint=ckpt, progress=False)  # a complete checkpoint at step 2
    real_save = torch.save

    def half_then_hang(obj, f):
        f = open(f, "wb") if isinstance(f, (str, os.PathLike)) else f
        buf = io.BytesIO()
        real_save(obj, buf)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        print("WRITING", flush=True)
        time.sleep(120)

    torch.save = half_then_hang
    train(toy(), CFG, steps=4, checkpoint=ckpt, resume=True, checkpoint_every=1, progress=False)
""")


def test_kill_9_during_a_checkpoint_write_leaves_the_previous_one(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER.format(tests=str(ROOT / "tests" / "core")), str(ckpt)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT, env=env)
    try:
        assert proc.stdout.readline().strip() == "WRITING"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert (tmp_path / "checkpoint.pt.tmp").stat().st_size > 0  # the write that was cut
    assert read_checkpoint(ckpt, resume=True)["step"] == 2  # the previous checkpoint, whole
    result = train(toy(), CFG, steps=4, checkpoint=ckpt, resume=True, progress=False)
    assert result.step == 4 and read_checkpoint(ckpt)["step"] == 4
    assert not (tmp_path / "checkpoint.pt.tmp").exists()  # the next save replaced the stale one


# ------------------------------------------------------------------ the loop written out (examples/lpt_d4rl.py)
def test_a_loop_written_over_training_run_is_train(tmp_path):
    from torchrl_lpt.train import TrainingRun

    ds = toy()
    ref = train(ds, CFG, steps=3, seed=1, checkpoint=tmp_path / "a.pt", log_every=1, progress=False)
    run = TrainingRun(ds, CFG, steps=3, seed=1, checkpoint=tmp_path / "b.pt", log_every=1, progress=False)
    seen = []
    for step in run:
        seen.append(step)
        sample = run.replay_buffer.sample()
        out = run.posterior(sample)
        metrics = run.mle_step(out, sample)
        run.write_back_chains(sample, out)
        assert np.isfinite(metrics["loss_action"]) and metrics["lr"] >= 0
    result = run.finish()
    assert seen == [0, 1, 2] and result.step == 3
    for (name, a), b in zip(ref.loss.state_dict().items(), result.loss.state_dict().values()):
        assert torch.equal(a, b), name
    assert torch.equal(ref.chains()["z0_chain"], result.chains()["z0_chain"])
    assert [h["step"] for h in result.history] == [1, 2, 3]
    assert read_checkpoint(tmp_path / "b.pt")["step"] == 3
    resumed = TrainingRun(ds, CFG, steps=5, seed=1, checkpoint=tmp_path / "b.pt", resume=True, progress=False)
    assert resumed.start == 3 and resumed.total == 5
