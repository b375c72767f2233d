"""Decision Transformer baseline: windows, the discrete cross-entropy, masked / sampled acting, learning."""
import importlib.util

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_lpt.baselines.dt import DTConfig, DTPolicy, discrete_dt_loss, dt_config, sample_windows
from torchrl_lpt.data import Episode, TrajectoryDataset

HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None
needs_transformers = pytest.mark.skipif(not HAS_TRANSFORMERS, reason="the DT baseline needs transformers")


def _discrete_dataset(n=12, obs_dim=3, n_actions=4, seed=0):
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n):
        T = int(rng.integers(2, 7))
        action = np.eye(n_actions, dtype=np.float32)[rng.integers(0, n_actions - 1, T)]  # never the last action
        mask = np.ones((T, n_actions), bool)
        mask[:, -1] = i % 2 == 0  # the last action is illegal in odd trajectories
        reward = np.zeros(T)
        reward[-1] = 1.0 if i % 3 else -1.0
        episodes.append(Episode(rng.normal(size=(T, obs_dim)).astype(np.float32), action, reward, mask))
    return TrajectoryDataset.from_episodes(episodes, n_actions=n_actions)


def test_windows_are_left_padded_with_the_final_return_on_valid_steps():
    ds = _discrete_dataset()
    K = 4
    batch = sample_windows(ds, 64, K, generator=torch.Generator().manual_seed(0))
    valid = batch["mask"]
    assert valid[:, -1].all() and batch["return_to_go"].shape == (64, K, 1)
    # valid steps are a suffix of the window
    assert (valid.long().diff(dim=1) >= 0).all()
    rtg = batch["return_to_go"][..., 0]
    finals = set(ds.returns.tolist())
    assert set(rtg[valid].tolist()) <= finals and (rtg[~valid] == 0).all()
    assert (batch["observation"][~valid] == 0).all() and (batch["action"][~valid] == 0).all()
    # each valid row of a window holds the return of one trajectory only
    per_window = [set(r[v].tolist()) for r, v in zip(rtg, valid)]
    assert all(len(s) == 1 for s in per_window)
    assert batch["action_mask"][~valid].all()
    assert batch["action"][valid].sum(-1).eq(1).all()


def test_discrete_loss_is_the_masked_cross_entropy_over_valid_steps():
    torch.manual_seed(0)
    B, K, A = 5, 3, 4
    logits = torch.randn(B, K, A, dtype=torch.float64)
    actor = TensorDictModule(lambda o, a, r: logits, in_keys=["observation", "action", "return_to_go"],
                             out_keys=["logits"])
    target = torch.randint(0, A - 1, (B, K))
    mask = torch.rand(B, K) > 0.3
    mask[:, -1] = True
    legal = torch.ones(B, K, A, dtype=torch.bool)
    legal[::2, :, -1] = False
    batch = TensorDict({"observation": torch.zeros(B, K, 2), "action": torch.nn.functional.one_hot(target, A).double(),
                        "return_to_go": torch.zeros(B, K, 1), "mask": mask, "action_mask": legal}, [B])
    # independent computation: log of the normalised exp over the legal actions
    num = logits.gather(-1, target[..., None])[..., 0]
    den = torch.log((logits.exp() * legal).sum(-1))
    expected = ((den - num) * mask).sum() / mask.sum()
    torch.testing.assert_close(discrete_dt_loss(actor, batch), expected)
    # an illegal action's logit does not matter
    logits[::2, :, -1] += 100.0
    torch.testing.assert_close(discrete_dt_loss(actor, batch), expected)


class _FixedLogits(torch.nn.Module):
    def __init__(self, logits):
        super().__init__()
        self.logits = logits

    def forward(self, observation, action, return_to_go):
        return self.logits.expand(*observation.shape[:-1], -1)


def _policy(logits, **kw):
    actor = TensorDictModule(_FixedLogits(logits), in_keys=["observation", "action", "return_to_go"],
                             out_keys=["logits"])
    return DTPolicy(actor, target_return=1.0, context_length=3, obs_dim=2, action_dim=logits.shape[-1],
                    discrete=True, **kw)


def _td(n, mask=None):
    td = TensorDict({"observation": torch.randn(n, 2), "is_init": torch.ones(n, 1, dtype=torch.bool)}, [n])
    if mask is not None:
        td["action_mask"] = mask
    return td


def test_discrete_policy_plays_the_most_likely_legal_action():
    policy = _policy(torch.tensor([0.0, 3.0, 1.0, 2.0]))
    mask = torch.tensor([[True, True, True, True], [True, False, True, True], [True, False, True, False]])
    out = policy(_td(3, mask))
    assert out["action"].argmax(-1).tolist() == [1, 3, 2]
    assert out["action"].sum(-1).eq(1).all()
    assert out["next", "dt_action"][:, -1].equal(out["action"])  # the window remembers the move
    assert policy(_td(3))["action"].argmax(-1).tolist() == [1, 1, 1]  # no mask: plain argmax


def test_sampled_policy_follows_the_masked_softmax():
    logits = torch.tensor([0.0, 1.0, 2.0, 5.0])
    policy = _policy(logits, sample=True)
    n = 20_000
    mask = torch.tensor([True, True, True, False]).expand(n, 4)
    torch.manual_seed(0)
    counts = policy(_td(n, mask))["action"].sum(0)
    assert counts[3] == 0
    p = torch.softmax(logits[:3], -1)
    expected = p * n
    chi2 = float(((counts[:3] - expected) ** 2 / expected).sum())
    assert chi2 < 13.8  # chi-square, 2 degrees of freedom, p = 0.001


def test_bad_input():
    with pytest.raises(ValueError, match="discrete"):
        DTPolicy(torch.nn.Identity(), target_return=1.0, context_length=3, obs_dim=2, action_dim=2, sample=True)
    with pytest.raises(KeyError, match="unknown DTConfig field 'hiden'"):
        dt_config(None, ["hiden=3"])
    with pytest.raises(ValueError, match="key=value"):
        dt_config(None, ["hidden"])
    assert dt_config({"hidden": 32}, ["lr=3e-4", "n_layers=2"]) == DTConfig(hidden=32, lr=3e-4, n_layers=2)


@needs_transformers
def test_acting_window_reproduces_the_training_forward():
    from torchrl_lpt.baselines.dt import DTNet, make_dt_actor

    ds = _discrete_dataset(n=4)
    cfg = DTConfig(hidden=16, n_layers=2, n_heads=2, context_length=3, dropout=0.0)
    torch.manual_seed(0)
    net = DTNet(ds.obs_dim, ds.action_dim, cfg, obs_loc=ds.obs_loc, obs_scale=ds.obs_scale, return_scale=1.0).eval()
    actor = make_dt_actor(net, discrete=True)
    policy = DTPolicy(actor, target_return=1.0, context_length=3, obs_dim=ds.obs_dim, action_dim=ds.action_dim,
                      discrete=True)
    T, K = 6, cfg.context_length
    obs = torch.randn(T, ds.obs_dim)
    td, acts = _td(1), []
    for t in range(T):
        td["observation"] = obs[t:t + 1]
        td = policy(td)
        acts.append(td["action"][0])
        td = TensorDict({"observation": obs[t:t + 1], "is_init": torch.zeros(1, 1, dtype=torch.bool),
                         **{k: td["next", k] for k in policy.STATE_KEYS}}, [1])
    acts = torch.stack(acts)
    with torch.no_grad():
        for t in range(T):  # the training-time input of the window ending at t, left-padded
            lo = max(0, t - K + 1)
            pad = K - (t + 1 - lo)
            o = torch.cat([torch.zeros(pad, ds.obs_dim), obs[lo:t + 1]])[None]
            a = torch.cat([torch.zeros(pad, ds.action_dim), acts[lo:t + 1]])[None]
            r = torch.cat([torch.zeros(pad, 1), torch.ones(t + 1 - lo, 1)])[None]
            logits = net(o, a, r)[0, -1]
            assert logits.argmax().item() == acts[t].argmax().item(), t


@needs_transformers
def test_discrete_dt_learns_to_condition_on_the_return():
    # Two behaviours from the same states: action 0 always wins, action 1 always loses.
    from torchrl_lpt.baselines.dt import train_dt

    rng = np.random.default_rng(0)
    episodes = []
    for i in range(40):
        col = i % 2
        T = 3
        reward = np.zeros(T)
        reward[-1] = 1.0 if col == 0 else -1.0
        episodes.append(Episode(rng.normal(size=(T, 2)).astype(np.float32),
                                np.eye(3, dtype=np.float32)[[col] * T], reward, np.ones((T, 3), bool)))
    ds = TrajectoryDataset.from_episodes(episodes, n_actions=3)
    res = train_dt(ds, DTConfig(hidden=16, n_layers=1, n_heads=2, context_length=2, lr=3e-3, batch_size=32,
                                dropout=0.0), steps=150, seed=0, progress=False)
    assert res.discrete and res.history[-1]["train/dt_loss"] < 0.2
    for y, col in ((1.0, 0), (-1.0, 1)):
        out = res.policy(y)(_td(8))
        assert out["action"].argmax(-1).eq(col).all(), y


# ------------------------------------------------------------------ return-to-go DT
def test_rtg_windows_hold_the_return_to_go_of_each_step():
    from _two_mode import two_mode_dataset

    rng = np.random.default_rng(3)
    episodes = [Episode(rng.normal(size=(T, 2)).astype(np.float32), rng.normal(size=(T, 1)).astype(np.float32),
                        rng.normal(size=T)) for T in (1, 4, 9, 6)]
    ds = TrajectoryDataset.from_episodes(episodes)
    K = 5
    # find each window's trajectory and end step from its observations, then recompute its tokens by hand
    batch = sample_windows(ds, 200, K, generator=torch.Generator().manual_seed(0), return_to_go=ds.returns_to_go())
    for obs, rtg, valid in zip(batch["observation"], batch["return_to_go"][..., 0], batch["mask"]):
        last = obs[-1]
        (i, t), = [(i, t) for i, ep in enumerate(episodes) for t in range(len(ep.reward))
                   if np.array_equal(ep.observation[t], last.numpy())]
        r = episodes[i].reward.astype(np.float32).astype(np.float64)
        expected = [sum(r[s:]) if s >= 0 else 0.0 for s in range(t - K + 1, t + 1)]
        np.testing.assert_allclose(rtg.numpy(), expected, rtol=1e-5, atol=1e-5)
        assert valid.tolist() == [s >= 0 for s in range(t - K + 1, t + 1)]
    with pytest.raises(ValueError, match="return_to_go must be"):
        sample_windows(ds, 4, K, return_to_go=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="conditioning"):
        DTConfig(conditioning="reward")
    assert two_mode_dataset().returns_to_go()[0].tolist() == [5, 4, 3, 2, 1]


class _RecordingActor(torch.nn.Module):
    """Records the return-to-go windows it is fed; acts +1 where the observation's first feature is > 0."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def forward(self, observation, action, return_to_go):
        self.seen.append(return_to_go[..., 0].clone())
        return torch.where(observation[..., :1] > 0, 1.0, -1.0)


def _rollout_with_recording(decrement, steps=12, K=3, target=2.5):
    from torchrl.envs import InitTracker, TransformedEnv

    from _two_mode import TwoModeEnv

    rec = _RecordingActor()
    actor = TensorDictModule(rec, in_keys=["observation", "action", "return_to_go"], out_keys=["action"])
    policy = DTPolicy(actor, target_return=target, context_length=K, obs_dim=2, action_dim=1, decrement=decrement)
    env = TransformedEnv(TwoModeEnv(horizon=5), InitTracker())
    env.append_transform(policy.make_tensordict_primer())
    env.set_seed(0)
    roll = env.rollout(steps, policy, break_when_any_done=False)
    return torch.stack(rec.seen)[:, 0], roll["next", "reward"][:, 0], roll["next", "done"][:, 0]


def test_rtg_policy_decrements_the_target_by_the_observed_rewards():
    K, target = 3, 2.5
    windows, reward, done = _rollout_with_recording(True, K=K, target=target)
    assert reward.sum() > 0 and done.sum() == 2  # episodes of 5, 5 and 2 steps; some rewards earned
    # the hand computation: token_t = target - rewards of this episode before t; left-padded windows
    tokens, t_in_ep, spent = [], [], 0.0
    for t in range(len(reward)):
        tokens.append(target - spent)
        t_in_ep.append(0 if t == 0 or done[t - 1] else t_in_ep[-1] + 1)
        spent = 0.0 if done[t] else spent + float(reward[t])
    for t, window in enumerate(windows):
        expected = [tokens[t - (K - 1 - k)] if t_in_ep[t] - (K - 1 - k) >= 0 else 0.0 for k in range(K)]
        torch.testing.assert_close(window, torch.tensor(expected), msg=f"step {t}")
    # without decrement (final-return specification) the token is the target throughout
    windows, _, _ = _rollout_with_recording(False, K=K, target=target)
    assert set(windows[:, -1].tolist()) == {target}


def test_rtg_policy_needs_its_env_transform():
    actor = TensorDictModule(_RecordingActor(), in_keys=["observation", "action", "return_to_go"], out_keys=["action"])
    policy = DTPolicy(actor, target_return=1.0, context_length=3, obs_dim=2, action_dim=1, decrement=True)
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        policy(_td(2))


@needs_transformers
def test_rtg_dt_acts_high_for_a_high_target_low_for_a_low_one_and_counts_down_in_between():
    # trajectory k acts +HIGH (reward 1) for its first k steps, then -HIGH (reward 0): the return-to-go
    # token alone says when to switch, so only a DT that subtracts the rewards it gets can hit a middle target
    from functools import partial

    from _two_mode import HIGH, TwoModeEnv
    from torchrl_lpt.baselines.dt import train_dt
    from torchrl_lpt.eval import evaluate

    rng, T = np.random.default_rng(0), 5
    episodes = []
    for i in range(48):
        k = i % (T + 1)
        sign = np.where(np.arange(T) < k, 1.0, -1.0)
        episodes.append(Episode(rng.normal(size=(T, 2)).astype(np.float32), (HIGH * sign[:, None]).astype(np.float32),
                                (sign > 0).astype(float), terminated=False))
    ds = TrajectoryDataset.from_episodes(episodes, return_scale=float(T))
    cfg = DTConfig(hidden=16, n_layers=1, n_heads=2, context_length=3, lr=3e-3, batch_size=32, dropout=0.0,
                   conditioning="rtg")
    res = train_dt(ds, cfg, steps=150, seed=0, progress=False)  # a final-return DT gets 2.5 and 5 for 2 and 4
    for target in (5.0, 0.0, 2.0, 4.0):
        out = evaluate(res.policy(target), partial(TwoModeEnv, horizon=T), episodes=2, n_envs=2, parallel=False,
                       max_steps=T, success_from=None, keep_rollouts=True)
        assert out.returns.tolist() == [target] * 2, target
        assert ((out.rollouts[0]["action"].abs() - HIGH).abs() < 0.2).all()
    # under delayed rewards the agent is told nothing before the end: the token stays at the target
    assert res.policy(5.0).decrement
    assert not train_dt(ds.delayed_rewards(), cfg, steps=1, progress=False).policy(5.0).decrement


# ------------------------------------------------------------------ saved DT baselines
@needs_transformers
def test_a_saved_dt_loads_back_and_acts_as_the_trained_one(tmp_path):
    # a final-return DT that acts +HIGH for target 5 and -HIGH for 0 (the two-mode task), saved and loaded:
    # the loaded policy must play the same episodes, with the data's normalisation (not the placeholders)
    from functools import partial

    from _two_mode import HIGH, TwoModeEnv, two_mode_dataset
    from torchrl_lpt.baselines.dt import load_dt, train_dt
    from torchrl_lpt.eval import evaluate

    ds = two_mode_dataset(n_traj=40, horizon=5)
    cfg = DTConfig(hidden=16, n_layers=1, n_heads=2, context_length=3, lr=3e-3, batch_size=32, dropout=0.0)
    res = train_dt(ds, cfg, steps=150, seed=0, progress=False)
    torch.save(res.state_dict(), tmp_path / "dt.pt")
    loaded = load_dt(tmp_path / "dt.pt")
    assert loaded.cfg == res.cfg and loaded.history == res.history and loaded.wall_time == res.wall_time
    assert not loaded.actor.training
    buffers = dict(loaded.actor.named_buffers())
    assert float(buffers["module.0.module.return_scale"]) == ds.return_scale == 5.0
    torch.testing.assert_close(buffers["module.0.module.obs_loc"], torch.as_tensor(ds.obs_loc, dtype=torch.float32))
    eval_kw = dict(episodes=2, n_envs=2, parallel=False, max_steps=5, success_from=None, keep_rollouts=True)
    for target, sign in ((5.0, 1.0), (0.0, -1.0)):
        a = evaluate(res.policy(target), partial(TwoModeEnv, horizon=5), **eval_kw)
        b = evaluate(loaded.policy(target), partial(TwoModeEnv, horizon=5), **eval_kw)
        torch.testing.assert_close(b.rollouts[0]["action"], a.rollouts[0]["action"])
        assert b.returns.tolist() == a.returns.tolist()
        assert ((b.rollouts[0]["action"] * sign - HIGH).abs() < 0.2).all(), target  # it learned both modes


@needs_transformers
def test_loading_refuses_what_is_not_a_dt_baseline(tmp_path):
    from _two_mode import two_mode_dataset
    from torchrl_lpt.baselines.dt import load_dt, train_dt

    with pytest.raises(FileNotFoundError, match="no DT baseline file .*none.pt"):
        load_dt(tmp_path / "none.pt")
    torch.save({"net": {}, "config": {}, "obs_dim": 2}, tmp_path / "bc.pt")  # a BC file's keys
    with pytest.raises(ValueError, match=r"bc.pt is not a DT baseline's state: missing \['actor', 'action_dim'\]"):
        load_dt(tmp_path / "bc.pt")
    with pytest.raises(ValueError, match="expected a DTResult.state_dict"):
        load_dt([1, 2])
    state = train_dt(two_mode_dataset(), DTConfig(hidden=16, n_layers=1, n_heads=2, context_length=3), steps=1,
                     progress=False).state_dict()
    with pytest.raises(ValueError, match="do not fit the saved config"):
        load_dt(state | {"config": state["config"] | {"hidden": 32}})
    with pytest.raises(KeyError, match="unknown DTConfig field"):
        load_dt(state | {"config": state["config"] | {"hiden": 32}})
    old = {k: v for k, v in state.items() if k not in ("history", "wall_time")}  # files saved before they were
    assert load_dt(old).history == [] and np.isnan(load_dt(old).wall_time)
