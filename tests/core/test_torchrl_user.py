"""LPT the way a TorchRL user writes it (issue #13): nested keys everywhere, their own replay
buffer and loop, a ``TensorDictSequential`` return head, ``reduction="none"``, evaluation with
a ``Collector`` over a ``SerialEnv`` whose target return comes from the tensordict.

The loop below is the one docs/contracts.md and the README show.
"""
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import (Compose, DoubleToFloat, GymEnv, InitTracker, RenameTransform, SerialEnv, TargetReturn,
                          TransformedEnv)
from torchrl.envs.utils import ExplorationType

from torchrl_lpt import LPTActor, LPTLoss
from torchrl_lpt.data import CropToLongest, TrajectoryDataset
from torchrl_lpt.eval import keep_num_threads
from torchrl_lpt.modules import ReturnHead, make_prior, make_trajectory_generator

LATENT = (2, 8)
OBS, ACT = ("agent", "obs"), ("agent", "act")


def step_wise_data(n_episodes=12, seed=0):
    """Offline data as TorchRL users hold it: TED transitions ``[N]`` with nested keys and an episode id.

    Episodes of 6-14 steps; each one's actions follow ``a = c * obs[0]`` with its own ``c``, and
    the reward makes the return grow with ``c`` (so ``y`` tells the plan apart).
    """
    g = torch.Generator().manual_seed(seed)
    steps = []
    for e in range(n_episodes):
        T = int(torch.randint(6, 15, (1,), generator=g))
        c = float(torch.rand((), generator=g) * 2 - 1)
        obs = torch.randn(T, 3, generator=g)
        act = (c * obs[:, :1]).clamp(-2, 2)
        done = torch.zeros(T, 1, dtype=torch.bool)
        done[-1] = True
        steps.append(TensorDict({
            OBS: obs, ACT: act, "episode": torch.full((T,), e),
            ("next", "reward"): torch.full((T, 1), c), ("next", "done"): done, ("next", "terminated"): done,
        }, [T]))
    return torch.cat(steps)


def test_torchrl_user_loop_trains_and_evaluates(tmp_path):
    torch.manual_seed(0)
    # -- data: step-wise TED -> one row per whole trajectory, in the user's own buffer ---------
    ds = TrajectoryDataset.from_ted(step_wise_data(), traj_key="episode", observation_keys=[OBS], action_key=ACT)
    rows = ds.data
    n = len(ds)
    data = TensorDict({
        OBS: rows["observation"], ACT: rows["action"], ("agent", "valid"): rows["mask"], "y": rows["return"],
        "length": rows["length"], "traj": rows["traj_index"],
        ("lpt", "chain"): torch.zeros(n, *LATENT), ("lpt", "chain_valid"): torch.zeros(n, dtype=torch.bool),
    }, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=4,
                                transform=CropToLongest(step_keys=[OBS, ACT, ("agent", "valid")]))
    rb.extend(data)

    # -- model: modules wired by (nested) keys; the return head is the user's own sequence -----
    prior = make_prior(LATENT, "mlp", hidden=16)
    generator = make_trajectory_generator(3, 1, in_keys=[OBS, ACT, "z"], latent_shape=LATENT, context_length=3,
                                          hidden=16, n_layers=2, n_heads=2, max_timestep=256, dropout=0.1,
                                          action_low=-2.0, action_high=2.0)
    return_head = TensorDictSequential(
        TensorDictModule(torch.nn.LayerNorm(LATENT[1]), in_keys=["z"], out_keys=["z_normed"]),
        TensorDictModule(ReturnHead(LATENT, hidden=16, return_loc=float(ds.returns.mean()), return_scale=5.0),
                         in_keys=["z_normed"], out_keys=["return_pred"]),
    )
    loss = LPTLoss(prior, generator, return_head, langevin_steps=4, reduction="none")
    loss.set_keys(observation=OBS, action=ACT, mask=("agent", "valid"), return_="y", traj_index="traj",
                  chain=("lpt", "chain"), chain_valid=("lpt", "chain_valid"), z0=("lpt", "z0"))
    optim = torch.optim.AdamW(loss.parameters(), lr=3e-3)

    # -- the loop ---------------------------------------------------------------------------------
    history = []
    for _ in range(40):
        sample = rb.sample()
        out = loss(sample)
        assert out.batch_size == sample.batch_size  # reduction="none": one loss per trajectory
        (out["loss_action"] + out["loss_return"]).mean().backward()
        optim.step()
        optim.zero_grad()
        loss.write_back_chains(rb, sample, out)
        history.append(out["loss_action"].mean().item())
    assert sum(history[-10:]) < sum(history[:10])  # it learns
    stored = rb.storage[torch.arange(n)]
    assert stored["lpt", "chain_valid"].any()  # persistent chains in the nested columns
    row = int(sample["index"][-1])
    assert torch.equal(stored["lpt", "chain"][row], out["lpt", "z0"][-1].float())

    # -- evaluation: Collector over a SerialEnv, target return from the tensordict ---------------
    # the actor's own target is absurd (planning refuses it): the rollout works only because
    # the actor plans for the TargetReturn transform's per-env value
    actor = LPTActor(loss.prior, loss.trajectory_generator, loss.return_head, target_return=1e9, langevin_steps=5)
    actor.set_keys(observation=OBS)

    def make_env():
        return TransformedEnv(GymEnv("Pendulum-v1"), Compose(
            DoubleToFloat(), InitTracker(), RenameTransform(in_keys=["observation"], out_keys=[OBS])))

    with keep_num_threads():
        env = TransformedEnv(SerialEnv(2, make_env), Compose(TargetReturn(float(ds.returns.max()), mode="constant"),
                                                             actor.make_tensordict_primer()))
        collector = Collector(env, actor, frames_per_batch=2 * 12, total_frames=2 * 12,
                              exploration_type=ExplorationType.DETERMINISTIC)
        batch = next(iter(collector))
        collector.shutdown()
    assert loss.trajectory_generator.training  # the actor acted in eval mode and left the modes alone
    assert batch.shape == (2, 12) and torch.isfinite(batch["action"]).all()
    assert not any("kv" in str(k) for k in batch.keys(True, True))  # the KV cache stays in the actor
    z = batch["next", "lpt_z"]
    assert torch.equal(z, z[:, :1].expand_as(z))  # one plan per episode
    with torch.no_grad():
        loss.trajectory_generator.eval()
        full = loss.trajectory_generator.module(batch[OBS], batch["action"], z[:, 0])  # the training forward
    torch.testing.assert_close(batch["action"], full, rtol=1e-5, atol=1e-6)


def test_a_user_return_head_is_called_through_its_keys():
    """The normalisation in front of the head is part of p(y | z): in the loss and in planning."""
    from torchrl_lpt.langevin import plan_log_prob
    head_module = ReturnHead(LATENT, hidden=8, sigma=0.5, return_loc=1.0, return_scale=2.0)
    scale = torch.nn.Parameter(torch.tensor(3.0))

    class Scale(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.s = scale

        def forward(self, z):
            return z * self.s

    head = TensorDictSequential(TensorDictModule(Scale(), in_keys=["z"], out_keys=["z_scaled"]),
                                TensorDictModule(head_module, in_keys=["z_scaled"], out_keys=["return_pred"]))
    prior = make_prior(LATENT, "identity")
    z0, y = torch.randn(5, *LATENT), torch.randn(5)
    expected = (-0.5 * z0.pow(2).flatten(1).sum(-1)  # log N(z0; 0, I) up to its constant
                + 2.0 * torch.distributions.Normal(head_module.predict_normalized(3 * z0), 0.5).log_prob((y - 1) / 2))
    torch.testing.assert_close(plan_log_prob(prior, head, y, guidance_weight=2.0)(z0), expected)

    gen = make_trajectory_generator(3, 1, latent_shape=LATENT, context_length=2, hidden=8, n_layers=1, n_heads=1,
                                    max_timestep=16, dropout=0.0)
    loss = LPTLoss(prior, gen, head, langevin_steps=1, langevin_noise=False, reduction="none")
    td = TensorDict({"observation": torch.randn(5, 4, 3), "action": torch.randn(5, 4, 1), "return": y,
                     "z0_chain": z0, "z0_chain_valid": torch.ones(5, dtype=torch.bool)}, [5])
    loss.langevin_steps_persistent = 0  # sample z0 = the chain: the terms are at a known z
    out = loss(td)
    ref = torch.distributions.Normal(head_module.predict_normalized(3 * z0), 0.5).log_prob((y - 1) / 2)
    torch.testing.assert_close(out["loss_return"], -0.25 * ref.detach())
    out["loss_return"].sum().backward()
    assert scale.grad is not None and scale.grad != 0  # the module in front trains


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_reductions_agree_with_the_per_trajectory_terms(reduction):
    gen = make_trajectory_generator(3, 2, latent_shape=LATENT, context_length=3, hidden=8, n_layers=1, n_heads=1,
                                    max_timestep=16, dropout=0.0)
    prior, head = make_prior(LATENT, "mlp", hidden=8), TensorDictModule(ReturnHead(LATENT, hidden=8), ["z"],
                                                                         ["return_pred"])
    B, T = 4, 6
    mask = torch.arange(T)[None] < torch.tensor([6, 3, 1, 5])[:, None]
    td = TensorDict({"observation": torch.randn(B, T, 3), "action": torch.randn(B, T, 2), "return": torch.randn(B),
                     "mask": mask, "z0_chain": torch.randn(B, *LATENT), "z0_chain_valid": torch.ones(B, dtype=bool)},
                    [B])
    kw = dict(langevin_steps_persistent=0)  # z0 = the chains: both losses see the same z0
    none = LPTLoss(prior, gen, head, reduction="none", **kw)(td)
    red = LPTLoss(prior, gen, head, reduction=reduction, **kw)(td)
    combine = torch.mean if reduction == "mean" else torch.sum
    for key in ("loss_action", "loss_return"):
        torch.testing.assert_close(red[key], combine(none[key]), msg=key)
    # "mean": every valid step weighs the same (the per-step mean of -log p over the batch)
    if reduction == "mean":
        with torch.no_grad():
            lp = gen.module.step_log_prob(gen.module(td["observation"], td["action"], prior(td.select(
                "z0_chain").rename_key_("z0_chain", "z0"))["z"]), td["action"], mask)
        torch.testing.assert_close(red["loss_action"], -lp.sum() / mask.sum())
    with pytest.raises(ValueError, match="reduction"):
        LPTLoss(prior, gen, head, reduction="avg")


def test_out_keys_select_out_keys_and_float64():
    gen = make_trajectory_generator(3, 2, latent_shape=LATENT, context_length=3, hidden=8, n_layers=1, n_heads=1,
                                    max_timestep=16)
    loss = LPTLoss(make_prior(LATENT, dim=4, dim_mults=(1, 2)), gen,
                   TensorDictModule(ReturnHead(LATENT, hidden=8), ["z"], ["return_pred"]), langevin_steps=2)
    td = TensorDict({"observation": torch.randn(3, 5, 3), "action": torch.randn(3, 5, 2), "return": torch.randn(3),
                     "traj_index": torch.arange(3)}, [3])
    out = loss(td)
    assert set(out.keys()) == set(loss.out_keys)  # every key the output carries is listed
    loss.select_out_keys("loss_action", "loss_return")
    out = loss(td)
    assert {"loss_action", "loss_return"} <= set(out.keys()) and "energy_before" not in out.keys()
    loss.reset_out_keys()
    assert "energy_before" in loss(td).keys()
    # float64 end to end: the Langevin noise, the chains and the terms follow the parameters' dtype
    loss = loss.double()
    out = loss(td.apply(lambda x: x.double() if x.is_floating_point() else x))
    assert out["z0"].dtype == torch.float64 and out["loss_action"].dtype == torch.float64
    out["loss_action"].backward()
    assert all(p.grad is None or p.grad.dtype == torch.float64 for p in loss.parameters())


def test_one_langevin_parametrisation_everywhere():
    import inspect

    from torchrl_lpt import OFFICIAL_LANGEVIN_STEP, infer_plan
    from torchrl_lpt.config import LPTConfig
    assert math.isclose(OFFICIAL_LANGEVIN_STEP, 0.3**2 / 2)
    defaults = lambda f: {k: v.default for k, v in inspect.signature(f).parameters.items()}  # noqa: E731
    cfg = LPTConfig()
    assert defaults(LPTLoss)["langevin_step_size"] == cfg.langevin_step_size == OFFICIAL_LANGEVIN_STEP
    assert defaults(LPTActor)["langevin_step_size"] == defaults(infer_plan)["step_size"] == cfg.plan_step_size
    assert defaults(LPTActor)["langevin_steps"] == defaults(infer_plan)["n_steps"] == cfg.plan_langevin_steps == 20


def _actor(**kw):
    gen = make_trajectory_generator(3, 1, latent_shape=LATENT, context_length=3, hidden=16, n_layers=2, n_heads=2,
                                    max_timestep=64, dropout=0.5, action_low=-2.0, action_high=2.0)
    return LPTActor(make_prior(LATENT, "mlp", hidden=8), gen, TensorDictModule(ReturnHead(LATENT, hidden=8), ["z"],
                                                                               ["return_pred"]),
                    target_return=0.0, langevin_steps=2, **kw)


def test_actor_acts_in_eval_mode_and_honours_the_exploration_type():
    from torchrl.envs.utils import set_exploration_type
    actor = _actor()
    actor.train()  # as the modules are while the loss trains them
    td = TensorDict({"observation": torch.randn(4, 3), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
    first = actor(td.clone())
    state = TensorDict({k: first["next", k] for k in actor.state_keys}, [4])
    state["observation"], state["is_init"] = torch.randn(4, 3), torch.zeros(4, 1, dtype=torch.bool)
    a = [actor(state.clone())["action"] for _ in range(2)]  # plan fixed: no dropout, no sampling
    assert torch.equal(a[0], a[1]) and actor.generator.training
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(actor(state.clone())["action"], a[0])
    with set_exploration_type(ExplorationType.RANDOM):  # what a Collector sets by default
        sampled = actor(state.clone())["action"]
    assert not torch.equal(sampled, a[0]) and ((sampled >= -2) & (sampled <= 2)).all()
    actor.sample = False  # forced: the mean even under RANDOM
    with set_exploration_type(ExplorationType.RANDOM):
        assert torch.equal(actor(state.clone())["action"], a[0])


def test_actor_plans_for_the_target_in_the_tensordict_per_env():
    actor = _actor()
    seen = []
    plan = actor.plan
    actor.plan = lambda n, y=None, device=None: (seen.append(y.clone()), plan(n, y, device))[1]
    td = TensorDict({"observation": torch.randn(3, 3), "is_init": torch.tensor([[True], [False], [True]]),
                     "target_return": torch.tensor([[1.0], [2.0], [3.0]])}, [3])
    actor(td)
    assert seen[0].tolist() == [1.0, 3.0]  # the envs that start an episode, their own targets
    td = td.exclude("target_return")
    actor(td)
    assert seen[1].tolist() == [0.0, 0.0]  # no key: the actor's target_return
    td["target_return"] = torch.tensor([[1.0], [float("nan")], [3.0]])
    td["is_init"][:] = True
    with pytest.raises(ValueError, match="target_return.*must be finite"):
        actor(td)
    with pytest.raises(ValueError, match="unknown"):
        actor.set_keys(obs="x")


def test_replan_now_keeps_the_window_and_the_step():
    torch.manual_seed(0)
    actor, window = _actor(), _actor(kv_cache=False)
    for p in actor.trajectory_generator.parameters():  # weights large enough that the plan visibly matters
        p.data.normal_(0, 0.3)
    window.load_state_dict(actor.state_dict())
    N = 3
    td = TensorDict({"observation": torch.randn(N, 3), "is_init": torch.ones(N, 1, dtype=torch.bool)}, [N])
    state = None
    for t in range(4):  # a few steps into the episode
        out = actor(td if state is None else state)
        state = TensorDict({k: out["next", k] for k in actor.state_keys}, [N])
        state["observation"], state["is_init"] = torch.randn(N, 3), torch.zeros(N, 1, dtype=torch.bool)
    state["lpt_replan"] = torch.tensor([[False], [True], [False]])
    state["target_return"] = torch.tensor([[0.0], [2.0], [0.0]])
    out = actor(state.clone())
    nxt = out["next"]
    assert torch.equal(nxt["lpt_z"][[0, 2]], state["lpt_z"][[0, 2]])  # the others keep their plan
    assert not torch.allclose(nxt["lpt_z"][1], state["lpt_z"][1])
    assert nxt["lpt_step"].flatten().tolist() == [5, 5, 5]  # no env started over
    assert torch.equal(nxt["lpt_obs"][:, :-1], state["lpt_obs"][:, 1:])  # the window goes on
    # the replanned env acts under its new plan from its whole window (the old plan's cache is dropped)
    replanned = state.exclude("lpt_replan", "target_return", "lpt_episode")
    replanned["lpt_z0"], replanned["lpt_z"] = nxt["lpt_z0"], nxt["lpt_z"]
    torch.testing.assert_close(out["action"], window(replanned)["action"], rtol=1e-5, atol=1e-6)


def test_bad_input_names_the_problem():
    from torchrl_lpt import write_back_chains
    gen = make_trajectory_generator(3, 1, in_keys=[OBS, ACT, "z"], latent_shape=LATENT, context_length=2, hidden=8,
                                    n_layers=1, n_heads=1, max_timestep=16)
    head = TensorDictModule(ReturnHead(LATENT, hidden=8), ["z"], ["return_pred"])
    loss = LPTLoss(make_prior(LATENT, "identity"), gen, head, langevin_steps=1)
    loss.set_keys(observation=OBS, action=("agent", "action"))  # the generator reads ("agent", "act")
    td = TensorDict({OBS: torch.randn(2, 4, 3), ("agent", "action"): torch.randn(2, 4, 1), "return": torch.randn(2)},
                    [2])
    with pytest.raises(KeyError, match=r"trajectory_generator reads .*agent.*act.*which the batch lacks"):
        loss(td)
    with pytest.raises(KeyError, match="no 'z0_new'"):
        write_back_chains(None, TensorDict({"index": torch.arange(2)}, [2]), TensorDict({"z0": torch.zeros(2)}, [2]),
                          z0_key="z0_new")
    with pytest.raises(TypeError, match="TensorDictModule around a TrajectoryGenerator"):
        LPTActor(make_prior(LATENT), TensorDictSequential(gen, head), head, target_return=0.0)  # head last
    with pytest.raises(TypeError, match="kv_cache_in_rollout was removed"):
        _actor(kv_cache_in_rollout=True)
    with pytest.raises(KeyError, match=r"no episode key .*traj"):
        TrajectoryDataset.from_ted(step_wise_data(2), traj_key="traj", observation_keys=[OBS], action_key=ACT)
    with pytest.raises(KeyError, match=r"no .*agent.*action"):
        TrajectoryDataset.from_ted(step_wise_data(2), traj_key="episode", observation_keys=[OBS],
                                   action_key=("agent", "action"))


def test_step_wise_layouts_become_the_same_trajectory_rows():
    from torchrl.data import ReplayBuffer, SliceSampler
    steps = step_wise_data(6, seed=1)
    ref = TrajectoryDataset.from_ted(steps, traj_key="episode", observation_keys=[OBS], action_key=ACT).data
    # a TorchRL buffer built for slices, and its storage: read whole, in storage order
    rb = ReplayBuffer(storage=LazyTensorStorage(len(steps)), sampler=SliceSampler(num_slices=2, traj_key="episode"),
                      batch_size=8)
    rb.extend(steps)
    for source in (rb, rb.storage):
        got = TrajectoryDataset.from_ted(source, traj_key="episode", observation_keys=[OBS], action_key=ACT).data
        for key in ("observation", "action", "return", "mask", "length"):
            assert torch.equal(got[key], ref[key]), key
    # [B, T] without an episode id (two env rows, each with episodes back to back), done under a nested key
    T = 10
    obs, reward = torch.randn(2, T, 3), torch.randn(2, T, 1)
    done = torch.zeros(2, T, 1, dtype=torch.bool)
    done[0, [3, 9]] = done[1, [6, 9]] = True
    td = TensorDict({OBS: obs, ACT: torch.randn(2, T, 1), ("next", "reward"): reward,
                     ("next", "agent", "done"): done}, [2, T])
    ds = TrajectoryDataset.from_ted(td, observation_keys=[OBS], action_key=ACT, done_keys=[("next", "agent", "done")])
    assert ds.lengths.tolist() == [4, 6, 7, 3]
    expected = [reward[0, :4].sum(), reward[0, 4:].sum(), reward[1, :7].sum(), reward[1, 7:].sum()]
    torch.testing.assert_close(ds.returns, torch.stack(expected))
    torch.testing.assert_close(ds.data["observation"][3, :3], obs[1, 7:])


def test_exports():
    import torchrl_lpt
    import torchrl_lpt.envs as envs
    from torchrl_lpt.actor import LPTActor as actor_class
    from torchrl_lpt.envs.connect_four import ConnectFourEnv
    from torchrl_lpt.envs.pointmaze import make_pointmaze_torchrl_env
    assert torchrl_lpt.LPTActor is actor_class and "LPTActor" in torchrl_lpt.__all__
    assert envs.make_pointmaze_torchrl_env is make_pointmaze_torchrl_env and envs.ConnectFourEnv is ConnectFourEnv
    with pytest.raises(AttributeError, match="no attribute 'make_typo'"):
        envs.make_typo
