"""The TorchRL user's loop of issue #30, end to end, with nested keys in and out.

A ``Collector`` fills a ``TensorDictReplayBuffer`` from a Gymnasium env whose observation and
action live under ``("agent", ...)``; ``TrajectoryDataset.from_ted`` reads the buffer;
``LPTLoss.set_keys`` names the nested keys and ``replay_buffer(keys=loss)`` writes the rows,
chain columns included, under them; an own optimiser loop trains, is checkpointed
(``state_dict``s of the loss, the optimiser and the replay buffer, sampler included) and
resumed bitwise; ``LPTActor`` with the same keys acts in a ``Collector`` over a ``SerialEnv``
with ``TargetReturn``.

Glue lines (beyond TorchRL / torch calls and this package's public API): 0. The resume saves
``torch.get_rng_state()`` beside the state dicts (``torch.save``): a torch call (the Langevin noise and the
sampler draw from torch's generator, as any TorchRL loop's exploration does).
"""
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import (Compose, DoubleToFloat, GymEnv, InitTracker, RenameTransform, SerialEnv, StepCounter,
                          TargetReturn, TransformedEnv)
from torchrl.envs.utils import ExplorationType

from torchrl_lpt import LPTActor, LPTLoss
from torchrl_lpt.data import TrajectoryDataset
from torchrl_lpt.eval import keep_num_threads
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator

LATENT = (2, 8)
OBS, ACT = ("agent", "obs"), ("agent", "act")
KEYS = dict(observation=OBS, action=ACT, mask=("agent", "valid"), return_=("agent", "return"),
            traj_index=("agent", "traj"), chain=("lpt", "chain"), chain_valid=("lpt", "chain_valid"), z0=("lpt", "z0"))


def make_env():
    return TransformedEnv(GymEnv("Pendulum-v1"), Compose(
        StepCounter(max_steps=8), DoubleToFloat(), InitTracker(),
        RenameTransform(in_keys=["observation"], out_keys=[OBS], in_keys_inv=["action"], out_keys_inv=[ACT])))


def make_loss(ds):
    torch.manual_seed(1)
    prior = make_prior(LATENT, "mlp", hidden=16)
    generator = make_trajectory_generator(3, 1, in_keys=[OBS, ACT, "z"], latent_shape=LATENT, context_length=3,
                                          hidden=16, n_layers=1, n_heads=1, max_timestep=16, dropout=0.1,
                                          action_low=-2.0, action_high=2.0)
    head = make_return_head(LATENT, hidden=16, return_loc=float(ds.returns.mean()), return_scale=10.0)
    loss = LPTLoss(prior, generator, head, langevin_steps=3, langevin_steps_persistent=1)
    loss.set_keys(**KEYS)
    rb = ds.replay_buffer(4, latent_shape=LATENT, keys=loss)
    return loss, torch.optim.Adam(loss.parameters(), lr=1e-3), rb


def train(loss, optim, rb, steps):
    for _ in range(steps):
        sample = rb.sample()
        out = loss(sample)
        optim.zero_grad()
        (out["loss_action"] + out["loss_return"]).backward()
        optim.step()
        loss.write_back_chains(rb, sample, out)


def test_the_torchrl_user_loop(tmp_path):
    torch.manual_seed(0)
    with keep_num_threads():  # TorchRL raises torch's thread count when a batched env closes
        # -- data: a Collector of a random policy fills the user's replay buffer, step-wise -------
        steps = TensorDictReplayBuffer(storage=LazyTensorStorage(48))
        collector = Collector(make_env(), None, frames_per_batch=48, total_frames=48)
        for batch in collector:
            steps.extend(batch)
        collector.shutdown()
        ds = TrajectoryDataset.from_ted(steps, traj_key=("collector", "traj_ids"), observation_keys=[OBS],
                                        action_key=ACT)
        assert len(ds) == 6 and ds.lengths.eq(8).all()

        # -- training, checkpointed after 3 steps, against 6 uninterrupted ---------------------------
        loss, optim, rb = make_loss(ds)
        torch.manual_seed(2)
        train(loss, optim, rb, 3)
        torch.save({"loss": loss.state_dict(), "optim": optim.state_dict(), "rb": rb.state_dict(),
                    "rng": torch.get_rng_state()}, tmp_path / "checkpoint.pt")
        train(loss, optim, rb, 3)
        uninterrupted = {k: v.clone() for k, v in loss.state_dict().items()}

        resumed, optim2, rb2 = make_loss(ds)
        checkpoint = torch.load(tmp_path / "checkpoint.pt")
        resumed.load_state_dict(checkpoint["loss"])
        optim2.load_state_dict(checkpoint["optim"])
        rb2.load_state_dict(checkpoint["rb"])
        torch.set_rng_state(checkpoint["rng"])
        train(resumed, optim2, rb2, 3)
        for name, value in resumed.state_dict().items():
            assert torch.equal(value, uninterrupted[name]), name  # bitwise
        assert torch.equal(rb2.storage[:][KEYS["chain"]], rb.storage[:][KEYS["chain"]])
        assert rb.storage[:][KEYS["chain_valid"]].any()  # the persistent chains, under the nested keys

        # -- evaluation: the actor with the same keys, in a Collector over a SerialEnv ------------------
        actor = LPTActor(loss.prior, loss.trajectory_generator, loss.return_head, target_return=1e9,
                         langevin_steps=2).set_keys(observation=OBS, action=ACT)
        assert set(actor.spec.keys(True, True)) >= {ACT, ("next", "lpt_z")}
        env = TransformedEnv(SerialEnv(2, make_env), Compose(TargetReturn(float(ds.returns.max()), mode="constant"),
                                                             actor.make_tensordict_primer()))
        collector = Collector(env, actor, frames_per_batch=16, total_frames=16,
                              exploration_type=ExplorationType.DETERMINISTIC)
        batch = next(iter(collector))
        collector.shutdown()
    assert batch.shape == (2, 8) and torch.isfinite(batch[ACT]).all() and batch[ACT].abs().le(2).all()
    z = batch["next", "lpt_z"]
    assert torch.equal(z, z[:, :1].expand_as(z))  # one plan per episode, for the TargetReturn's y


def test_the_actor_takes_the_generator_the_loss_takes():
    """An observation encoder in front of the generator: trained through the loss, run by the actor at
    each step, the actions those of the training forward on the encoded observations."""
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule, TensorDictSequential

    torch.manual_seed(0)
    encoder = TensorDictModule(torch.nn.Linear(3, 4), in_keys=["observation"], out_keys=["obs_enc"])
    generator = TensorDictSequential(encoder, make_trajectory_generator(
        4, 1, in_keys=["obs_enc", ACT, "z"], latent_shape=LATENT, context_length=3, hidden=16, n_layers=1,
        n_heads=1, max_timestep=16, action_low=-2.0, action_high=2.0))
    prior, head = make_prior(LATENT, "mlp", hidden=8), make_return_head(LATENT, hidden=8)
    loss = LPTLoss(prior, generator, head, langevin_steps=1)
    loss.set_keys(observation=OBS, action=ACT)
    B, T = 2, 5
    batch = TensorDict({OBS: torch.randn(B, T, 3), ACT: torch.rand(B, T, 1), "return": torch.randn(B)}, [B])
    loss(batch)["loss_action"].backward()
    assert encoder.module.weight.grad is not None  # the encoder trains through the loss

    actor = LPTActor(prior, generator, head, target_return=0.0, langevin_steps=1)
    actor.set_keys(observation=OBS, action=ACT)
    assert actor.tensor_keys.observation == OBS and actor.in_keys[0] == OBS  # the env key the encoder reads
    assert isinstance(actor.tensor_keys, LPTActor._AcceptedKeys)
    spec = actor.spec
    assert spec[ACT].shape == (1,) and spec[ACT].space.low.item() == -2.0 and ("next", "lpt_step") in spec.keys(True)
    obs, td, actions = torch.randn(B, T, 3), None, []
    for t in range(T):
        state = {} if td is None else {k: td["next", k] for k in actor.state_keys}
        td = actor(TensorDict({OBS: obs[:, t], "is_init": torch.full((B, 1), t == 0), **state}, [B]))
        assert spec[ACT].is_in(td[ACT])
        actions.append(td[ACT])
    with torch.no_grad():
        generator.eval()  # the actor acts without dropout
        full = generator.module[-1].module(encoder.module(obs), torch.stack(actions, 1), td["next", "lpt_z"])
    torch.testing.assert_close(torch.stack(actions, 1), full, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="unknown.*obs"):
        actor.set_keys(obs="x")
