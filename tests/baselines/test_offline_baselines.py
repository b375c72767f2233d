"""BC / %BC, CQL and IQL: each learns the two-mode task and runs in evaluate(); bad input is refused early."""
from functools import partial

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from _two_mode import HIGH, TwoModeEnv, two_mode_dataset
from torchrl_lpt.baselines.bc import BCConfig, bc_config, top_fraction_trajectories, train_bc
from torchrl_lpt.baselines.cql import CQLConfig, cql_config, train_cql
from torchrl_lpt.baselines.iql import IQLConfig, iql_reward_scale, train_iql
from torchrl_lpt.data import Episode, TrajectoryDataset
from torchrl_lpt.eval import evaluate

SMALL = dict(hidden=32, batch_size=64)


def _greedy(result, n=200, obs_dim=2):
    td = TensorDict({"observation": torch.randn(n, obs_dim)}, [n])
    with torch.no_grad():
        return result.policy()(td)["action"][:, 0]


def _score(policy, episodes=4):
    return evaluate(policy, partial(TwoModeEnv, horizon=5), episodes=episodes, n_envs=2, parallel=False, max_steps=5,
                    success_from=None)


# ------------------------------------------------------------------------ BC
def test_bc_matches_the_average_behaviour_and_pct_bc_the_best_trajectories():
    # mean action 0.25 * 0.8 - 0.75 * 0.8 = -0.4; enough steps that a small MLP cannot memorise the noise
    ds = two_mode_dataset(n_traj=400, high_fraction=0.25)
    res = train_bc(ds, BCConfig(**SMALL, lr=3e-3), steps=300, progress=False)
    action = _greedy(res)
    assert abs(action.mean() - (-0.4)) < 0.08 and action.std() < 0.15
    top = train_bc(ds, BCConfig(**SMALL, lr=3e-3, top_fraction=0.25), steps=300, progress=False)
    assert top.n_traj_used == 100 and (_greedy(top) - HIGH).abs().max() < 0.1
    assert _score(top.policy()).returns.tolist() == [5.0] * 4
    assert res.history[-1]["train/bc_loss"] < res.history[0]["train/bc_loss"]
    assert set(res.state_dict()) >= {"net", "config", "obs_dim", "action_dim"}


def test_top_fraction_takes_whole_trajectories_by_return_until_the_steps_are_covered():
    returns = torch.tensor([1.0, 5.0, 3.0, 5.0, 0.0])
    lengths = torch.tensor([10, 2, 4, 3, 1])  # 20 steps
    # by return: 1 (5, 2 steps), 3 (5, 3 steps), 2 (3, 4 steps), 0, 4
    assert top_fraction_trajectories(returns, lengths, 0.1).tolist() == [1]  # 2 steps reach ceil(2.0)
    assert top_fraction_trajectories(returns, lengths, 0.11).tolist() == [1, 3]  # ceil(2.2) = 3 > 2
    assert top_fraction_trajectories(returns, lengths, 0.45).tolist() == [1, 3, 2]
    assert top_fraction_trajectories(returns, lengths, 1.0).tolist() == [1, 3, 2, 0, 4]
    assert top_fraction_trajectories(returns, lengths, 1e-9).tolist() == [1]  # at least one


def test_discrete_bc_plays_the_most_frequent_legal_action():
    rng = np.random.default_rng(0)
    episodes = []
    for i in range(200):
        T = 4
        choice = np.where(rng.random(T) < 0.7, 2, 0)  # action 2 most of the time, 0 otherwise, never 1 or 3
        mask = np.ones((T, 4), bool)
        mask[:, 3] = False
        episodes.append(Episode(rng.normal(size=(T, 2)).astype(np.float32), np.eye(4, dtype=np.float32)[choice],
                                np.zeros(T), mask))
    ds = TrajectoryDataset.from_episodes(episodes, n_actions=4)
    res = train_bc(ds, BCConfig(**SMALL, lr=3e-3), steps=200, progress=False)
    n = 16
    td = TensorDict({"observation": torch.randn(n, 2), "action_mask": torch.ones(n, 4, dtype=torch.bool)}, [n])
    assert res.policy()(td)["action"].argmax(-1).eq(2).all()
    td["action_mask"][:, 2] = False  # the favourite is illegal: the next most likely legal one, never 1 or 3
    out = res.policy()(td)["action"]
    assert out.argmax(-1).eq(0).all() and out.sum(-1).eq(1).all()


def test_bc_refuses_bad_input_before_training():
    with pytest.raises(ValueError, match="top_fraction"):
        BCConfig(top_fraction=0.0)
    with pytest.raises(KeyError, match="unknown BCConfig field 'hiden'"):
        bc_config(None, ["hiden=3"])
    assert bc_config({"hidden": 8}, ["top_fraction=0.1"]) == BCConfig(hidden=8, top_fraction=0.1)
    ds = two_mode_dataset()
    ds.data["action"] *= 2  # outside the tanh bound
    with pytest.raises(ValueError, match=r"outside the actor's bound"):
        train_bc(ds, steps=1, progress=False)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        train_bc(two_mode_dataset(), steps=0, progress=False)


# ------------------------------------------------------------------------ CQL
def test_cql_acts_in_the_high_reward_mode_and_its_penalty_lowers_q():
    # a quarter of the data earn 1 per step: BC would act -0.4, CQL's greedy action goes to the rewarded mode
    ds = two_mode_dataset(high_fraction=0.25)
    kw = dict(**SMALL, actor_lr=3e-3, critic_lr=3e-3, alpha_lr=3e-3, num_random=4, gamma=0.5, reward_scale=10.0)
    res = train_cql(ds, CQLConfig(**kw, min_q_weight=1.0), steps=100, seed=0, progress=False)
    assert (_greedy(res) > 0.5).all()
    assert _score(res.policy()).returns.tolist() == [5.0] * 4
    # conservatism (CQL's lower bound on the policy's value): the same run without the penalty values the
    # policy's own action higher
    plain = train_cql(ds, CQLConfig(**kw, min_q_weight=0.0), steps=100, seed=0, progress=False)
    obs = ds.transitions()["observation"]
    with torch.no_grad():
        act = res.policy()(TensorDict({"observation": obs}, [len(obs)]))["action"]
    assert res.q_values(obs, act).mean() < plain.q_values(obs, act).mean() - 0.5
    assert {"train/loss_cql", "train/loss_qvalue", "train/alpha"} <= set(res.history[-1])
    assert res.state_dict()["algorithm"] == "cql"


def test_cql_and_iql_refuse_bad_input_before_training():
    ds = two_mode_dataset()
    eps = [Episode(np.zeros((2, 1), np.float32) + i, np.zeros((2, 1), np.float32), np.ones(2)) for i in range(3)]
    with pytest.raises(ValueError, match="'terminated' flags"):
        train_cql(TrajectoryDataset.from_episodes(eps), steps=1, progress=False)  # built without termination flags
    disc = TrajectoryDataset.from_episodes(
        [Episode(np.ones((2, 1), np.float32) * i, np.eye(3, dtype=np.float32)[[0, 1]], np.ones(2), terminated=True)
         for i in range(2)], n_actions=3)
    with pytest.raises(ValueError, match="continuous actions"):
        train_iql(disc, steps=1, progress=False)
    big = two_mode_dataset()
    big.data["action"] *= 1.5
    with pytest.raises(ValueError, match="outside the actor's bound"):
        train_cql(big, steps=1, progress=False)
    with pytest.raises(ValueError, match="gamma"):
        CQLConfig(gamma=1.5)
    with pytest.raises(ValueError, match="expectile"):
        IQLConfig(expectile=1.0)
    with pytest.raises(ValueError, match="key=value"):
        cql_config(None, ["min_q_weight"])
    assert iql_reward_scale(ds) == pytest.approx(1000 / 5)


# ------------------------------------------------------------------------ IQL
def test_iql_acts_in_the_high_reward_mode():
    ds = two_mode_dataset(high_fraction=0.25)
    res = train_iql(ds, IQLConfig(**SMALL, actor_lr=3e-3, critic_lr=3e-3, value_lr=3e-3, gamma=0.5, reward_scale=5.0,
                                  temperature=10.0), steps=200, seed=0, progress=False)
    assert (_greedy(res) > 0.3).all()
    assert _score(res.policy()).returns.tolist() == [5.0] * 4
    # the critic tells the modes apart by about the reward gap (5 per step, scaled)
    obs = ds.transitions()["observation"][:64]
    q_hi = res.q_values(obs, torch.full((64, 1), HIGH)).min(0).values
    q_lo = res.q_values(obs, torch.full((64, 1), -HIGH)).min(0).values
    assert (q_hi > q_lo + 1.0).all()
