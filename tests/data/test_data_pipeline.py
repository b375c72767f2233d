"""Data pipeline: Minari round trip, TED / HDF5 readers, the trajectory replay buffer, bad input, CLI."""
from __future__ import annotations

import warnings

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_lpt.data import Episode, TrajectoryDataset, flatten_observation, write_minari_dataset
from torchrl_lpt.data.__main__ import main as cli
from torchrl_lpt.generators import maze2d

MAZE = "maze2d-umaze"
MAZE_ID = maze2d.dataset_id(MAZE)
STEPS = 3000


@pytest.fixture(scope="module")
def maze_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    maze2d.generate(MAZE, steps=STEPS, root=root, seed=1, ref_episodes=2, progress=False)
    return root


@pytest.fixture
def env_root(maze_root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(maze_root))
    return maze_root


def _synthetic(lengths, obs_dim=3, act_dim=2, seed=0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    return [Episode(rng.normal(size=(n, obs_dim)).astype(np.float32), rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                    rng.integers(0, 2, n).astype(np.float64)) for n in lengths]


# ------------------------------------------------------------------ Minari round trip
def test_generated_dataset_loads_with_minari(env_root):
    ds = minari.load_dataset(MAZE_ID)
    assert ds.total_steps == STEPS
    meta = ds.storage.metadata
    assert meta["ref_max_score"] > meta["ref_min_score"]
    assert meta["torchrl_lpt"]["seed"] == 1 and meta["torchrl_lpt"]["steps"] == STEPS
    eval_env = ds.recover_environment(eval_env=True)
    assert eval_env.spec.kwargs["maze_map"][1][1] == "g"
    assert eval_env.spec.max_episode_steps == 300


def test_round_trip_is_exact(env_root):
    ds = minari.load_dataset(MAZE_ID)
    data = TrajectoryDataset.from_minari(MAZE_ID).data
    episodes = list(ds.iterate_episodes())
    assert data.shape[0] == len(episodes)
    assert torch.equal(data["traj_index"], torch.arange(len(episodes)))
    for i, ep in enumerate(episodes):
        n = len(ep.rewards)
        assert ep.truncations[-1] and not ep.truncations[:-1].any() and not ep.terminations.any()
        assert data["length"][i] == n
        assert data["return"][i] == np.float32(ep.rewards.sum())
        assert data["mask"][i, :n].all() and not data["mask"][i, n:].any()
        obs = flatten_observation(ep.observations, ds.observation_space)[:-1]
        assert np.array_equal(data["observation"][i, :n].numpy(), obs)
        assert np.array_equal(data["action"][i, :n].numpy(), ep.actions)
        assert not data["observation"][i, n:].any()
        # step rewards, how it ended and the observation after the last action are kept for the baselines
        assert np.array_equal(data["reward"][i, :n].numpy(), ep.rewards.astype(np.float32))
        assert not data["reward"][i, n:].any()
        assert not data["terminated"][i]  # maze trajectories are truncated, never terminated
        assert np.array_equal(data["final_observation"][i].numpy(),
                              flatten_observation(ep.observations, ds.observation_space)[-1])
        if i:  # the agent is never reset between trajectories
            assert np.array_equal(episodes[i - 1].observations["observation"][-1], ep.observations["observation"][0])
    # ...but never reach LPT's batches
    batch = TrajectoryDataset.from_minari(MAZE_ID).replay_buffer(4).sample()
    assert "reward" not in batch.keys() and ("next", "reward") not in batch.keys(True)


def test_rewards_follow_the_eval_env_rule(env_root):
    ds = minari.load_dataset(MAZE_ID)
    compute_reward = ds.recover_environment(eval_env=True).unwrapped.compute_reward
    total = 0.0
    for ep in ds.iterate_episodes():
        achieved, desired = ep.observations["achieved_goal"][1:], ep.observations["desired_goal"][1:]
        np.testing.assert_array_equal(ep.rewards, (np.linalg.norm(achieved - desired, axis=-1) <= 0.45).astype(float))
        np.testing.assert_array_equal(ep.rewards, compute_reward(achieved, desired, None))
        total += ep.rewards.sum()
    assert total > 0  # some trajectories do pass by the evaluation goal


def test_metadata_and_scales_reach_the_dataset(env_root):
    ds = TrajectoryDataset.from_minari(MAZE_ID, root=env_root)
    assert ds.return_scale == 100.0 and ds.return_loc == 0.0
    assert ds.ref_scores[1] > ds.ref_scores[0]
    assert ds.obs_dim == 8 and ds.action_dim == 2 and not ds.discrete
    assert ds.max_length == int(ds.lengths.max()) <= 300
    valid = ds.data["observation"][ds.data["mask"]].double()
    torch.testing.assert_close(ds.obs_loc, valid.mean(0).float())
    torch.testing.assert_close(ds.obs_scale, valid.std(0, unbiased=False).float())


def test_unknown_id_lists_what_exists(maze_root):
    with pytest.raises(FileNotFoundError, match=r"torchrl_lpt/maze2d-umaze-v0.*generate"):
        TrajectoryDataset.from_minari("torchrl_lpt/nothing-v0", root=maze_root)


@pytest.mark.parametrize("typo", ["maze2d-typo", "torchrl_lpt/maze2d-umaze-v1"])
def test_unknown_or_malformed_id_names_the_closest_match(maze_root, typo):
    # "maze2d-typo" has no "-vN": Minari's own parser dies in int(None) on it
    with pytest.raises(FileNotFoundError) as err:
        TrajectoryDataset.from_minari(typo, root=maze_root)
    msg = str(err.value)
    assert f"{typo!r} not found under {maze_root}" in msg
    assert "did you mean 'maze2d-umaze'?" in msg or "did you mean 'torchrl_lpt/maze2d-umaze-v0'?" in msg
    assert "Local datasets: torchrl_lpt/maze2d-umaze-v0" in msg
    generators = msg.split("Generators: ")[1].split(".")[0].split(", ")
    assert {"connect-four", "maze2d-large", "maze2d-umaze"} <= set(generators), generators
    assert "--root DIR" in msg and "root=..." not in msg


def test_all_zero_minari_data_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    from minari.data_collector import EpisodeBuffer

    buffer = EpisodeBuffer(observations=np.zeros((4, 3)), actions=np.zeros((3, 2), np.float32), rewards=np.zeros(3),
                           terminations=np.array([0, 0, 1], bool), truncations=np.zeros(3, bool))
    box = gym.spaces.Box(-1, 1, (3,))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers("test/zeros-v0", [buffer], observation_space=box,
                                           action_space=gym.spaces.Box(-1, 1, (2,)))
    with pytest.raises(ValueError, match="zero"):
        TrajectoryDataset.from_minari("test/zeros-v0")


def test_discrete_actions_become_one_hot_with_mask(tmp_path):
    rng = np.random.default_rng(0)
    episodes = []
    for n in (3, 5):
        mask = rng.random((n + 1, 4)) < 0.7
        episodes.append({"observations": rng.normal(size=(n + 1, 6)), "actions": rng.integers(0, 4, n),
                         "rewards": np.r_[np.zeros(n - 1), 1.0], "terminations": np.r_[np.zeros(n - 1, bool), True],
                         "truncations": np.zeros(n, bool), "infos": {"action_mask": mask}})
    write_minari_dataset("test/discrete-v0", episodes, root=tmp_path, observation_space=gym.spaces.Box(-9, 9, (6,)),
                         action_space=gym.spaces.Discrete(4))
    ds = TrajectoryDataset.from_minari("test/discrete-v0", root=tmp_path)
    assert ds.discrete and ds.n_actions == 4 and ds.action_dim == 4
    for i, ep in enumerate(episodes):
        n = len(ep["rewards"])
        assert torch.equal(ds.data["action"][i, :n].argmax(-1), torch.as_tensor(ep["actions"]))
        assert torch.equal(ds.data["action"][i, :n].sum(-1), torch.ones(n))
        assert torch.equal(ds.data["action_mask"][i, :n], torch.as_tensor(ep["infos"]["action_mask"][:n]))
        assert ds.data["action_mask"].dtype == torch.bool


# ------------------------------------------------------------------ writer: bad input, atomicity
def _good_episode(n=4):
    return {"observations": np.ones((n + 1, 2)), "actions": np.ones((n, 1), np.float32), "rewards": np.ones(n),
            "terminations": np.r_[np.zeros(n - 1, bool), True], "truncations": np.zeros(n, bool)}


@pytest.mark.parametrize(
    "episodes, match",
    [
        ([], "no episodes"),
        ([{**_good_episode(), "observations": np.zeros((5, 2)), "actions": np.zeros((4, 1), np.float32)}], "zero"),
        ([{**_good_episode(), "terminations": np.zeros(4, bool)}], "no done flag"),
        ([{**_good_episode(), "actions": np.ones((3, 1), np.float32)}], "actions"),
        ([_good_episode(), {**_good_episode(), "observations": np.ones((4, 2))}], "episode 1"),
    ],
    ids=["empty", "all-zero", "no-done", "short-actions", "short-observations"],
)
def test_writer_refuses_bad_input_and_writes_nothing(tmp_path, episodes, match):
    with pytest.raises((ValueError, KeyError), match=match):
        write_minari_dataset("test/bad-v0", episodes, root=tmp_path, observation_space=gym.spaces.Box(-2, 2, (2,)),
                             action_space=gym.spaces.Box(-2, 2, (1,)))
    assert not any(tmp_path.iterdir())


def test_writer_failure_inside_minari_leaves_nothing(tmp_path, monkeypatch):
    original = minari.create_dataset_from_buffers

    def write_then_fail(*args, **kwargs):  # Minari has written its files, then something breaks
        original(*args, **kwargs)
        raise OSError("disk full")

    monkeypatch.setattr(minari, "create_dataset_from_buffers", write_then_fail)
    with pytest.raises(OSError, match="disk full"):
        write_minari_dataset("test/bad-v0", [_good_episode()], root=tmp_path,
                             observation_space=gym.spaces.Box(-2, 2, (2,)), action_space=gym.spaces.Box(-2, 2, (1,)))
    assert not any(tmp_path.iterdir())


def test_writer_exists_and_force(tmp_path):
    kw = dict(root=tmp_path, observation_space=gym.spaces.Box(-2, 2, (2,)), action_space=gym.spaces.Box(-2, 2, (1,)))
    write_minari_dataset("test/ok-v0", [_good_episode(4)], **kw)
    with pytest.raises(FileExistsError):
        write_minari_dataset("test/ok-v0", [_good_episode(4)], **kw)
    write_minari_dataset("test/ok-v0", [_good_episode(6)], force=True, **kw)
    assert TrajectoryDataset.from_minari("test/ok-v0", root=tmp_path).lengths.tolist() == [6]
    assert [p.name for p in tmp_path.iterdir()] == ["test"]  # no staging / trash left


# ------------------------------------------------------------------ TED and HDF5 sources
def _ted(lengths_per_env):
    """Collector-like TED data [n_envs, T] with ('collector', 'traj_ids'), episodes laid end to end per env."""
    n_envs, T = len(lengths_per_env), sum(lengths_per_env[0])
    ids = torch.zeros(n_envs, T, dtype=torch.long)
    done = torch.zeros(n_envs, T, 1, dtype=torch.bool)
    next_id = 0
    for env, lengths in enumerate(lengths_per_env):
        t = 0
        for n in lengths:
            ids[env, t:t + n] = next_id
            done[env, t + n - 1] = True
            t, next_id = t + n, next_id + 1
    reward = torch.arange(n_envs * T, dtype=torch.float32).reshape(n_envs, T, 1)
    return TensorDict({"observation": torch.randn(n_envs, T, 3), "action": torch.randn(n_envs, T, 2),
                       "collector": {"traj_ids": ids},
                       "next": {"reward": reward, "done": done, "terminated": done.clone(),
                                "truncated": torch.zeros_like(done), "observation": torch.randn(n_envs, T, 3)}},
                      batch_size=[n_envs, T])


def test_from_ted_groups_by_trajectory_id():
    td = _ted([[2, 3, 1], [4, 2]])
    ds = TrajectoryDataset.from_ted(td)
    assert ds.lengths.tolist() == [2, 3, 1, 4, 2]
    rewards = td["next", "reward"].reshape(-1)
    assert ds.returns.tolist() == [rewards[0:2].sum(), rewards[2:5].sum(), rewards[5], rewards[6:10].sum(),
                                   rewards[10:12].sum()]
    assert torch.equal(ds.data["observation"][3, :4], td["observation"][1, :4])


def test_from_ted_accepts_a_replay_buffer():
    td = _ted([[2, 3, 1]]).reshape(-1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(td)
    assert TrajectoryDataset.from_ted(rb).lengths.tolist() == [2, 3, 1]
    # and without an episode id: split at the done flags
    del td["collector"]
    assert TrajectoryDataset.from_ted(td).lengths.tolist() == [2, 3, 1]


def test_from_ted_refuses_or_drops_unfinished_trajectories():
    td = _ted([[2, 3, 1]])
    td["next", "done"][0, -1] = False
    td["next", "terminated"][0, -1] = False
    with pytest.raises(ValueError, match="no done flag"):
        TrajectoryDataset.from_ted(td)
    assert TrajectoryDataset.from_ted(td, drop_incomplete=True).lengths.tolist() == [2, 3]


def _write_hdf5(path, n=10, done_at=(3, 7), **override):
    arrays = {"observations": np.arange(n * 2, dtype=np.float32).reshape(n, 2) + 1, "actions": np.ones((n, 1)),
              "rewards": np.arange(n, dtype=np.float64), "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool)}
    arrays["terminals"][done_at[0]] = True
    arrays["timeouts"][done_at[1]] = True
    arrays.update(override)
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            if v is not None:
                f[k] = v


def test_from_hdf5_splits_at_terminals_and_timeouts(tmp_path):
    _write_hdf5(tmp_path / "d.hdf5")
    ds = TrajectoryDataset.from_hdf5(tmp_path / "d.hdf5", d4rl_name="maze2d-medium-v1")
    assert ds.lengths.tolist() == [4, 4, 2]  # the steps after the last flag form a trajectory (as D4RL loaders do)
    assert ds.returns.tolist() == [0 + 1 + 2 + 3, 4 + 5 + 6 + 7, 8 + 9]
    assert ds.ref_scores == (13.13, 277.39) and ds.return_scale == 100.0


@pytest.mark.parametrize(
    "override, match",
    [({"timeouts": None}, "missing datasets"), ({"actions": np.ones((9, 1))}, "same length"),
     ({"terminals": np.zeros(10, bool), "timeouts": np.zeros(10, bool)}, "no step has terminals")],
    ids=["missing-key", "mismatched-lengths", "no-done"],
)
def test_from_hdf5_bad_input(tmp_path, override, match):
    _write_hdf5(tmp_path / "d.hdf5", **override)
    with pytest.raises((KeyError, ValueError), match=match):
        TrajectoryDataset.from_hdf5(tmp_path / "d.hdf5")


def test_from_episodes_bad_input():
    with pytest.raises(ValueError, match="empty"):
        TrajectoryDataset.from_episodes([])
    bad = Episode(np.ones((3, 2), np.float32), np.ones((2, 1), np.float32), np.ones(3))
    with pytest.raises(ValueError, match="mismatched"):
        TrajectoryDataset.from_episodes([bad])


@pytest.mark.parametrize("field", ["observation", "action", "reward"])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_nan_or_inf_in_the_data_is_refused(field, value):
    episodes = _synthetic([4, 6, 5])
    getattr(episodes[1], field)[3] = value  # before: accepted, then "non-finite loss" at the first step
    with pytest.raises(ValueError, match=rf"toy: trajectory 1: {field} has NaN/inf at step 3 \(of 6\)"):
        TrajectoryDataset.from_episodes(episodes, source="toy")


def test_all_zero_episodes_are_refused():
    zeros = [Episode(np.zeros((4, 3), np.float32), np.zeros((4, 2), np.float32), np.arange(4.0)) for _ in range(3)]
    with pytest.raises(ValueError, match="toy: every observation and action is zero"):
        TrajectoryDataset.from_episodes(zeros, source="toy")


# ------------------------------------------------------------------ replay buffer
def test_samples_carry_index_and_are_cropped():
    ds = TrajectoryDataset.from_episodes(_synthetic([3, 50, 7, 9, 4, 12]))
    rb = ds.replay_buffer(3, crop=True)
    for _ in range(20):
        batch = rb.sample()
        longest = int(batch["length"].max())
        assert batch["observation"].shape[:2] == (3, longest) and batch["mask"].shape == (3, longest)
        expected = ds.data[batch["index"]]
        assert torch.equal(batch["traj_index"], batch["index"])
        assert torch.equal(batch["observation"], expected["observation"][:, :longest])
        assert torch.equal(batch["action"], expected["action"][:, :longest])
        assert torch.equal(batch["return"], expected["return"])
    assert ds.replay_buffer(3, crop=False).sample()["observation"].shape[1] == 50


def test_length_sampler_frequencies_follow_length():
    lengths = [1, 2, 4, 8, 16, 32]
    ds = TrajectoryDataset.from_episodes(_synthetic(lengths))
    rb = ds.replay_buffer(1000, sampler="length", crop=False)
    counts = torch.bincount(torch.cat([rb.sample()["index"] for _ in range(20)]), minlength=len(lengths)).double()
    p = torch.tensor(lengths, dtype=torch.float64) / sum(lengths)
    n = counts.sum()
    sigma = (n * p * (1 - p)).sqrt()
    assert ((counts - n * p).abs() < 5 * sigma).all(), (counts, n * p)
    uniform = ds.replay_buffer(1000, sampler="uniform", crop=False)
    counts = torch.bincount(torch.cat([uniform.sample()["index"] for _ in range(20)]), minlength=len(lengths))
    assert counts.min() > 0.8 * counts.double().mean()


def test_chain_columns_write_back_to_exactly_the_sampled_rows():
    ds = TrajectoryDataset.from_episodes(_synthetic([3, 5, 7, 9, 4, 6, 8, 2]))
    rb = ds.replay_buffer(3, latent_shape=(2, 3))
    assert not rb.storage[:]["z0_chain_valid"].any() and not rb.storage[:]["z0_chain"].any()
    batch = rb.sample()
    assert batch["z0_chain"].shape == (3, 2, 3) and batch["z0_chain_valid"].shape == (3,)
    index = batch["index"]
    z0 = torch.randn(3, 2, 3)
    rb.storage.set(index, TensorDict({"z0_chain": z0, "z0_chain_valid": torch.ones(3, dtype=torch.bool)}, [3]))
    stored = rb.storage[:]
    written = torch.zeros(len(ds), dtype=torch.bool)
    written[index] = True
    assert torch.equal(stored["z0_chain_valid"], written)
    assert not stored["z0_chain"][~written].any()
    last = {int(i): z for i, z in zip(index, z0)}  # a row sampled twice keeps its last write
    for i, z in last.items():
        assert torch.equal(stored["z0_chain"][i], z)
    assert torch.equal(stored["observation"], ds.data["observation"])  # the rest is untouched
    again = rb.sample()
    assert torch.equal(again["z0_chain_valid"], written[again["index"]])
    restored = ds.replay_buffer(3, latent_shape=(2, 3))  # chains travel with the buffer's state
    restored.load_state_dict(rb.state_dict())
    assert torch.equal(restored.storage[:]["z0_chain"], stored["z0_chain"])


def test_bad_sampler_name():
    with pytest.raises(ValueError, match="sampler must be"):
        TrajectoryDataset.from_episodes(_synthetic([2])).replay_buffer(2, sampler="nope")


def test_buffer_feeds_lpt_loss(env_root):
    modules = pytest.importorskip("torchrl_lpt.modules")
    from torchrl_lpt import LPTLoss, write_back_chains

    ds = TrajectoryDataset.from_minari(MAZE_ID)
    latent = (4, 8)
    rb = ds.replay_buffer(4, sampler="length", latent_shape=latent)
    loss = LPTLoss(modules.make_prior(latent),
                   modules.make_trajectory_generator(ds.obs_dim, ds.action_dim, latent_shape=latent, context_length=8,
                                                     n_layers=1, hidden=16),
                   modules.make_return_head(latent), langevin_steps=2)
    batch = rb.sample()
    out = loss(batch)
    (out["loss_action"] + out["loss_return"]).backward()
    write_back_chains(rb, batch, out)
    assert rb.storage[batch["index"]]["z0_chain_valid"].all()


# ------------------------------------------------------------------ command line
def test_cli_generate_reuse_and_info(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(maze2d, "REF_EPISODES", 2)
    assert cli(["generate", MAZE, "--steps", "600", "--root", str(tmp_path), "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "trajectories" in out and "return" in out and "ref_max" in out
    meta = tmp_path / "torchrl_lpt" / "maze2d-umaze-v0" / "data" / "metadata.json"
    stamp = meta.stat().st_mtime_ns
    assert cli(["generate", MAZE, "--steps", "600", "--root", str(tmp_path), "--seed", "3"]) == 0
    assert "reusing" in capsys.readouterr().out and meta.stat().st_mtime_ns == stamp
    assert cli(["info", MAZE_ID, "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "steps 600" in out and "return" in out and '"seed": 3' in out


def test_cli_errors_are_clear(tmp_path, capsys):
    assert cli(["generate", "maze3d", "--root", str(tmp_path)]) == 2
    assert "available" in capsys.readouterr().err
    assert cli(["info", "torchrl_lpt/none-v0", "--root", str(tmp_path)]) == 2
    assert "not found" in capsys.readouterr().err


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        cli(["generate", MAZE, "--steps", "0", "--root", str(tmp_path)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1
    assert "error: argument --steps: must be >= 1, got 0" in err
    with pytest.raises(SystemExit):
        cli(["generate", MAZE, "--seed", "-1", "--root", str(tmp_path)])
    assert "argument --seed: must be >= 0, got -1" in capsys.readouterr().err
    assert cli(["generate", "maze2d-umze", "--root", str(tmp_path)]) == 2
    assert "did you mean 'maze2d-umaze'?" in capsys.readouterr().err
    assert cli(["info", "maze2d-typo", "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'maze2d-typo' not found" in err and "did you mean 'maze2d-umaze'?" in err
    assert not list(tmp_path.iterdir())  # nothing generated


def test_checkpoint_chain_columns_round_trip_through_the_buffer():
    from torchrl_lpt.chains import chain_columns, set_chain_columns

    rng = np.random.default_rng(0)
    episodes = [Episode(rng.normal(size=(t, 3)).astype(np.float32), rng.normal(size=(t, 2)).astype(np.float32),
                        np.ones(t)) for t in (3, 5, 4)]
    ds = TrajectoryDataset.from_episodes(episodes)
    rb = ds.replay_buffer(2, latent_shape=(2, 4))
    chains = {"z0_chain": torch.randn(3, 2, 4), "z0_chain_valid": torch.tensor([True, False, True])}
    set_chain_columns(rb, chains)
    got = chain_columns(rb)
    assert torch.equal(got["z0_chain"], chains["z0_chain"]) and torch.equal(got["z0_chain_valid"],
                                                                               chains["z0_chain_valid"])
    batch = rb.sample()  # the sampled rows carry the restored chains
    assert torch.equal(batch["z0_chain"], chains["z0_chain"][batch["index"]])
    got["z0_chain"].zero_()  # a copy: the buffer keeps its chains
    assert torch.equal(chain_columns(rb)["z0_chain"], chains["z0_chain"])
    with pytest.raises(ValueError, match="checkpoint chains have shape"):
        set_chain_columns(rb, {"z0_chain": torch.zeros(3, 4, 2), "z0_chain_valid": torch.zeros(3, dtype=torch.bool)})


@pytest.mark.filterwarnings("ignore:last_cursor is None")  # torchrl: a storage written with set(), not extend()
def test_length_sampler_weights_survive_rb_dumps_and_loads(tmp_path):
    from torchrl_lpt.data import LengthProportionalSampler

    rng = np.random.default_rng(0)
    episodes = [Episode(rng.normal(size=(t, 3)).astype(np.float32), rng.normal(size=(t, 2)).astype(np.float32),
                        np.ones(t)) for t in (3, 5, 4)]
    ds = TrajectoryDataset.from_episodes(episodes)
    rb = ds.replay_buffer(2, sampler=LengthProportionalSampler(torch.tensor([1.0, 0.0, 0.0])))
    rb.dumps(tmp_path / "rb")
    other = ds.replay_buffer(2, sampler=LengthProportionalSampler(torch.tensor([0.0, 1.0, 1.0])))
    other.loads(tmp_path / "rb")
    assert torch.equal(other.sampler.weights, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    assert (other.sample()["index"] == 0).all()  # the restored weights draw the rows
    with pytest.raises(FileNotFoundError, match="LengthProportionalSampler.dumps"):
        LengthProportionalSampler(torch.ones(3)).loads(tmp_path)
