"""Step rewards in TrajectoryDataset: kept from every source, delayed, returns-to-go, TED transitions."""
import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_lpt.data import Episode, TrajectoryDataset


def _episodes(lengths=(3, 5, 2), obs_dim=2, terminated=(True, False, False), seed=0):
    rng = np.random.default_rng(seed)
    return [Episode(rng.normal(size=(n, obs_dim)).astype(np.float32), rng.uniform(-1, 1, (n, 1)).astype(np.float32),
                    rng.normal(size=n), terminated=term, final_observation=rng.normal(size=obs_dim).astype(np.float32))
            for n, term in zip(lengths, terminated)]


def test_step_rewards_are_padded_with_zeros_and_sum_to_the_return():
    eps = _episodes()
    ds = TrajectoryDataset.from_episodes(eps)
    assert ds.data["reward"].dtype == torch.float32 and ds.data["reward"].shape == (3, 5)
    for i, ep in enumerate(eps):
        n = len(ep.reward)
        assert np.array_equal(ds.data["reward"][i, :n].numpy(), ep.reward.astype(np.float32))
        assert not ds.data["reward"][i, n:].any()
        assert ds.returns[i] == np.float32(ep.reward.sum())
        assert np.array_equal(ds.data["final_observation"][i].numpy(), ep.final_observation)
    assert ds.data["terminated"].tolist() == [True, False, False]
    assert ds.reward_mode == "dense"


def test_per_trajectory_facts_are_kept_only_when_every_trajectory_has_them():
    eps = _episodes()
    eps[1] = eps[1]._replace(terminated=None, final_observation=None)
    data = TrajectoryDataset.from_episodes(eps).data
    assert "terminated" not in data.keys() and "final_observation" not in data.keys()
    with pytest.raises(ValueError, match="terminated"):
        TrajectoryDataset.from_episodes(eps).transitions()
    bad = eps[0]._replace(final_observation=np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="trajectory 0: final_observation has shape"):
        TrajectoryDataset.from_episodes([bad])


def test_delayed_rewards_keep_each_total_exactly_at_the_last_step():
    rng = np.random.default_rng(1)
    eps = [Episode(rng.normal(size=(n, 3)).astype(np.float32), rng.normal(size=(n, 2)).astype(np.float32),
                   rng.normal(3.0, 1.0, n), terminated=False) for n in rng.integers(1, 200, 40)]
    ds = TrajectoryDataset.from_episodes(eps)
    before = ds.data["reward"].clone()
    late = ds.delayed_rewards()
    reward = late.data["reward"]
    assert torch.equal(reward.sum(1), ds.returns)  # bit-exact: one non-zero per row, equal to the return
    last = torch.zeros_like(ds.data["mask"])
    last[torch.arange(len(ds)), ds.lengths - 1] = True
    assert not reward[~last].any() and torch.equal(reward[last], ds.returns)
    # LPT's view is untouched; the original dataset too
    assert torch.equal(late.returns, ds.returns) and late.data["observation"] is ds.data["observation"]
    assert torch.equal(late.obs_loc, ds.obs_loc) and late.return_scale == ds.return_scale
    assert torch.equal(ds.data["reward"], before) and ds.reward_mode == "dense" and late.reward_mode == "delayed"
    # and what LPT trains on is identical
    a, b = ds.replay_buffer(8, crop=False).storage[:], late.replay_buffer(8, crop=False).storage[:]
    assert set(a.keys()) == set(b.keys()) and "reward" not in a.keys()
    assert all(torch.equal(a[k], b[k]) for k in a.keys())


def test_returns_to_go_match_a_hand_computation():
    eps = _episodes(lengths=(4, 1, 6))
    ds = TrajectoryDataset.from_episodes(eps)
    rtg = ds.returns_to_go()
    assert rtg.shape == (3, 6) and rtg.dtype == torch.float32
    for i, ep in enumerate(eps):
        r = ep.reward.astype(np.float32).astype(np.float64)
        expected = [sum(r[t:]) for t in range(len(r))] + [0.0] * (6 - len(r))
        np.testing.assert_allclose(rtg[i].numpy(), expected, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(rtg[:, 0], ds.returns)
    # delayed: the return-to-go is the final return at every valid step (DT's delayed-reward setting)
    late = ds.delayed_rewards().returns_to_go()
    assert torch.equal(late, ds.returns[:, None] * ds.data["mask"])


def test_transitions_follow_the_trajectories_and_tell_terminations_from_truncations():
    eps = _episodes(lengths=(3, 2), terminated=(True, False))
    ds = TrajectoryDataset.from_episodes(eps)
    td = ds.transitions()
    assert td.shape == (5,)
    assert td["traj_index"].tolist() == [0, 0, 0, 1, 1] and td["step"].tolist() == [0, 1, 2, 0, 1]
    obs = np.concatenate([e.observation for e in eps])
    next_obs = np.stack([obs[1], obs[2], eps[0].final_observation, obs[4], eps[1].final_observation])
    assert np.array_equal(td["observation"].numpy(), obs)
    assert np.array_equal(td["next", "observation"].numpy(), next_obs)
    assert np.array_equal(td["action"].numpy(), np.concatenate([e.action for e in eps]))
    np.testing.assert_array_equal(td["next", "reward"][:, 0].numpy(),
                                  np.concatenate([e.reward for e in eps]).astype(np.float32))
    assert td["next", "terminated"][:, 0].tolist() == [False, False, True, False, False]
    assert td["next", "truncated"][:, 0].tolist() == [False, False, False, False, True]
    assert td["next", "done"][:, 0].tolist() == [False, False, True, False, True]
    # delayed: the reward is sparse, the total of each trajectory on its last transition
    late = ds.delayed_rewards().transitions()["next", "reward"][:, 0]
    assert late.tolist() == [0, 0, ds.returns[0].item(), 0, ds.returns[1].item()]


def test_without_a_final_observation_the_last_step_bootstraps_from_its_own():
    eps = [e._replace(final_observation=None) for e in _episodes(lengths=(3, 2), terminated=(False, False))]
    td = TrajectoryDataset.from_episodes(eps).transitions()
    assert torch.equal(td["next", "observation"][2], td["observation"][2])
    assert torch.equal(td["next", "observation"][4], td["observation"][4])
    assert torch.equal(td["next", "observation"][0], td["observation"][1])


def test_ted_reader_keeps_terminations_truncations_and_the_next_observation():
    T = 6
    done = torch.tensor([0, 1, 0, 0, 0, 1], dtype=torch.bool)[:, None]
    truncated = torch.tensor([0, 0, 0, 0, 0, 1], dtype=torch.bool)[:, None]
    td = TensorDict({"observation": torch.randn(T, 3), "action": torch.randn(T, 2),
                     "next": {"observation": torch.randn(T, 3), "reward": torch.arange(T).float()[:, None],
                              "done": done, "truncated": truncated}}, [T])
    ds = TrajectoryDataset.from_ted(td)  # no 'terminated' key: done & ~truncated
    assert ds.lengths.tolist() == [2, 4] and ds.data["terminated"].tolist() == [True, False]
    assert torch.equal(ds.data["final_observation"], td["next", "observation"][[1, 5]])
    assert torch.equal(ds.data["reward"][1], torch.tensor([2.0, 3, 4, 5]))
    td["next", "terminated"] = done & ~truncated
    assert TrajectoryDataset.from_ted(td).data["terminated"].tolist() == [True, False]
    del td["next", "truncated"], td["next", "terminated"], td["next", "observation"]
    data = TrajectoryDataset.from_ted(td).data  # only 'done': how they ended is unknown
    assert "terminated" not in data.keys() and "final_observation" not in data.keys()


def test_hdf5_reader_keeps_terminals_and_next_observations(tmp_path):
    n = 10
    obs = np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    terminals, timeouts = np.zeros(n, bool), np.zeros(n, bool)
    terminals[3], timeouts[7] = True, True
    with h5py.File(tmp_path / "d.hdf5", "w") as f:
        f["observations"], f["actions"], f["rewards"] = obs, np.ones((n, 1)), np.arange(n, dtype=np.float64)
        f["terminals"], f["timeouts"], f["next_observations"] = terminals, timeouts, obs + 100
    ds = TrajectoryDataset.from_hdf5(tmp_path / "d.hdf5")
    assert ds.lengths.tolist() == [4, 4, 2]
    assert ds.data["terminated"].tolist() == [True, False, False]  # a timeout, then the end of the data
    assert torch.equal(ds.data["final_observation"], torch.from_numpy(obs[[3, 7, 9]] + 100))
    assert ds.data["reward"][1].tolist() == [4, 5, 6, 7]
