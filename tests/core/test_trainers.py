"""LPT in TorchRL's Trainer: persistent chains written back, both reductions, the schedule stepped."""
import pytest
import torch

from _examples import load_example
from _two_mode import two_mode_dataset
from torchrl_lpt import LPTLoss
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator
from torchrl_lpt.trainers import LPTOptimizationStepper, OfflineCollector, lpt_trainer

LATENT = (2, 8)


def _loss(reduction):
    torch.manual_seed(0)
    gen = make_trajectory_generator(2, 1, latent_shape=LATENT, context_length=1, hidden=16, n_layers=1, max_timestep=8,
                                    dropout=0.0)
    return LPTLoss(make_prior(LATENT, "mlp"), gen, make_return_head(LATENT, hidden=16), reduction=reduction,
                   langevin_steps=5, langevin_steps_persistent=2)


@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_the_trainer_takes_lpt_steps_and_writes_the_chains_back(reduction):
    loss = _loss(reduction)
    data = two_mode_dataset(16)
    rb = data.replay_buffer(8, latent_shape=LATENT)
    opt = torch.optim.AdamW(loss.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (1 + s))
    before = [p.detach().clone() for p in loss.parameters()]
    trainer = lpt_trainer(loss, rb, opt, steps=6, grad_clip=0.25, scheduler=sched, progress_bar=False)
    trainer.train()
    assert sched.last_epoch == 6  # one optimizer and one schedule step per trainer step
    valid = rb.storage["z0_chain_valid"][:16]
    assert valid.sum() >= 8  # 6 batches of 8 rows of 16: each sampled row got its chain
    assert (rb.storage["z0_chain"][:16][valid].abs().sum(-1).sum(-1) > 0).all()
    assert not (rb.storage["z0_chain"][:16][~valid] != 0).any()
    assert any(not torch.equal(a, b) for a, b in zip(before, loss.parameters()))


def test_the_stepper_returns_scalar_metrics_and_refuses_a_trainer_without_optimizer():
    loss = _loss("none")
    rb = two_mode_dataset(8).replay_buffer(4, latent_shape=LATENT)
    stepper = LPTOptimizationStepper(rb)

    class T:
        loss_module, optimizer = loss, torch.optim.SGD(loss.parameters(), lr=1e-3)

    out = stepper.step(T(), None)
    assert set(out.keys()) >= {"loss_action", "loss_return"} and out["loss_action"].shape == ()
    T.optimizer = None
    with pytest.raises(ValueError, match="optimizer="):
        stepper.step(T(), None)
    with pytest.raises(ValueError, match="grad_clip"):
        LPTOptimizationStepper(rb, grad_clip=0.0)
    with pytest.raises(ValueError, match="n_batches >= 1"):
        OfflineCollector(0)
    assert len(OfflineCollector(3)) == 3 and sum(1 for _ in OfflineCollector(3)) == 3


def test_the_trainer_example_runs_and_its_checkpoint_loads(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ex = load_example("lpt_trainer")
    res = ex.main(["--dataset", "maze2d-umaze", "--dataset-steps", "1500", "--steps", "3", "--reduction", "none",
                   "--out", str(tmp_path / "run")])
    assert res["chains_valid"] > 0
    from torchrl_lpt.checkpoint import load_checkpoint

    loss, cfg, state = load_checkpoint(res["checkpoint"])
    assert state["step"] == 3 and int(state["chains"]["z0_chain_valid"].sum()) == res["chains_valid"]
    torch.testing.assert_close(loss.state_dict(), res["loss"].state_dict())
