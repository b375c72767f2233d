"""AntMaze evaluation plumbing: a Minari AntMaze dataset -> the example's env factory, the flattening, success.

No AntMaze data can be made here without a trained Ant policy, so a tiny dataset in Minari's layout is
written from random actions (one episode is moved onto the goal), only to exercise the reader, the eval
env that ``recover_environment(eval_env=True)`` gives, success read from the env's ``info["success"]``, and the
example end to end with the AntMaze baselines.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_lpt.data import TrajectoryDataset, flatten_observation, write_minari_dataset

DATASET_ID = "test/antmaze-umaze-v0"
STEPS = 10


def _umaze_env():
    import gymnasium_robotics
    from gymnasium_robotics.envs.maze import maps

    gym.register_envs(gymnasium_robotics)
    maze = [list(row) for row in maps.U_MAZE]
    maze[1][1], maze[3][1] = maps.GOAL, maps.RESET  # D4RL's umaze: start at one tip of the U, goal at the other
    return gym.make("AntMaze_UMaze-v5", maze_map=maze, continuing_task=False, max_episode_steps=STEPS)


def _put_ant_on_goal(env) -> None:
    ant, goal = env.unwrapped.ant_env, env.unwrapped.goal
    qpos = ant.data.qpos.copy()
    qpos[:2] = goal
    ant.set_state(qpos, np.zeros_like(ant.data.qvel))


def _stack(observations):
    if isinstance(observations[0], dict):
        return {k: _stack([o[k] for o in observations]) for k in observations[0]}
    return np.stack(observations)


@pytest.fixture(scope="module")
def antmaze_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    env = _umaze_env()
    episodes = []
    for seed, reach in enumerate([False, False, True]):
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        ep = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
        for t in range(STEPS):
            if reach and t == 4:
                _put_ant_on_goal(env)
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(("observations", "actions", "rewards", "terminations", "truncations"),
                                  (obs, action, reward, terminated, truncated)):
                ep[key].append(value)
            if terminated or truncated:
                break
        episodes.append({k: _stack(v) if k == "observations" else np.asarray(v) for k, v in ep.items()})
    write_minari_dataset(DATASET_ID, episodes, root=root, observation_space=env.observation_space,
                         action_space=env.action_space, env_spec=env.spec, eval_env_spec=env.spec)
    return root


def test_reader_and_preset(antmaze_root):
    from torchrl_lpt.presets import preset_for

    ds = TrajectoryDataset.from_minari(DATASET_ID, root=antmaze_root)
    assert ds.obs_dim == 105 + 2 + 2 and ds.action_dim == 8  # Ant-v5's observation, then achieved / desired goal
    assert ds.returns.tolist() == [0.0, 0.0, 1.0] and ds.data["terminated"].tolist() == [False, False, True]
    assert "kitchen_tasks" not in ds.metadata
    assert preset_for(DATASET_ID).name == "antmaze" and preset_for("D4RL/antmaze/umaze-v1").name == "antmaze"


def test_example_env_factory_flattens_and_reads_success(antmaze_root):
    from _examples import load_example

    from torchrl_lpt.eval import _with_success, episode_success

    ds = TrajectoryDataset.from_minari(DATASET_ID, root=antmaze_root)
    make_env, maze = load_example("lpt_d4rl").env_factory(ds, DATASET_ID, antmaze_root)
    assert maze is None
    env = _with_success(make_env)
    assert env.observation_spec["observation"].shape == (ds.obs_dim,) and "success" in env.observation_spec.keys()
    td = env.reset()
    gym_env = env.base_env._env
    goal = gym_env.unwrapped.goal
    np.testing.assert_allclose(td["observation"][-2:].numpy(), goal, rtol=1e-5)  # desired_goal comes last
    assert not td["success"].item()

    _put_ant_on_goal(gym_env)  # the env's own goal test (info["success"]) decides, and pays the sparse reward
    td["action"] = torch.zeros(8)
    out = env.step(td)
    assert out["next", "success"].item() and out["next", "reward"].item() == 1.0 and out["next", "terminated"].item()
    roll = out.unsqueeze(0).unsqueeze(0)  # [n_envs=1, T=1], as evaluate() sees it
    assert episode_success(roll, torch.ones(1, 1, dtype=torch.bool), "auto").tolist() == [True]


def test_flattening_matches_the_data(antmaze_root):
    import minari

    from torchrl_lpt.data.minari_io import minari_root

    ds = TrajectoryDataset.from_minari(DATASET_ID, root=antmaze_root)
    with minari_root(antmaze_root):
        dataset = minari.load_dataset(DATASET_ID)
        episode = next(iter(dataset.iterate_episodes()))
    flat = flatten_observation(episode.observations, dataset.observation_space)
    np.testing.assert_array_equal(ds.data["observation"][0, :STEPS].numpy(), flat[:-1])
    np.testing.assert_array_equal(flat[:, :105], episode.observations["observation"].astype(np.float32))


def test_evaluate_reports_a_success_rate(antmaze_root):
    from tensordict.nn import TensorDictModule

    from _examples import load_example
    from torchrl_lpt.eval import evaluate

    ds = TrajectoryDataset.from_minari(DATASET_ID, root=antmaze_root)
    make_env, _ = load_example("lpt_d4rl").env_factory(ds, DATASET_ID, antmaze_root)
    still = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 8), in_keys=["observation"], out_keys=["action"])
    result = evaluate(still, make_env, episodes=2, n_envs=2, max_steps=STEPS + 2, parallel=False)
    assert result.success is not None and result.success.tolist() == [False, False]  # standing still: not there
    assert result.lengths.tolist() == [STEPS, STEPS] and result.returns.tolist() == [0.0, 0.0]
    assert result.summary()["eval/success_rate"] == 0.0


def test_the_example_trains_and_evaluates_lpt_and_the_antmaze_baselines(antmaze_root, tmp_path):
    """The example on AntMaze data, as a user runs it: LPT, DT-final, DT-RTG, BC and IQL (the usual AntMaze
    baselines, issue #32) train on the flattened observations and play the eval env, which reads success."""
    import json

    from _examples import HAS_TRANSFORMERS, load_example

    baselines = ["--baseline", "bc", "--baseline", "iql"]
    if HAS_TRANSFORMERS:
        baselines += ["--baseline", "dt", "--baseline", "dt-rtg"]
    out = tmp_path / "run"
    code = load_example("lpt_d4rl").cli([
        "--dataset", DATASET_ID, "--root", str(antmaze_root), "--out", str(out), "--steps", "2", "--seeds", "0",
        "--eval-episodes", "2", "--n-envs", "2", "--no-plots", "--heldout-fraction", "0", *baselines,
        "dt.train_steps=2", "bc.train_steps=2", "iql.train_steps=2"])
    assert code == 0
    payload = json.loads((out / "results.json").read_text())
    expected = {"LPT", "LPT-EI", "BC", "IQL"} | ({"DT-final", "DT-RTG"} if HAS_TRANSFORMERS else set())
    assert set(payload["aggregate"]) == expected
    for method in expected:  # the env's info["success"] reached the table: a rate, here 0 (no plan reaches the goal
        row = payload["aggregate"][method]  # from the U's tip in STEPS steps)
        assert row["success_mean"] == 0.0, (method, row)
    assert payload["config"]["name"] == "antmaze"  # the preset the id picks
