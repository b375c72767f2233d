"""Maze2D: evaluation envs, waypoint controller, observation flattening, references, generator registry."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from gymnasium import spaces

from torchrl_lpt.data import (D4RL_REF_SCORES, d4rl_reference_scores, flatten_observation, normalized_score,
                              observation_keys)
from torchrl_lpt.envs.pointmaze import MAZES, WaypointController, make_pointmaze_env, make_pointmaze_torchrl_env
from torchrl_lpt.generators import GENERATORS, get_generator, maze2d

# Measured: 50/50 random (start, goal) pairs reached in every maze, without action noise and with D4RL's 0.5.
MIN_SUCCESS_RATE = 0.9


@pytest.mark.parametrize("name", sorted(MAZES))
@pytest.mark.parametrize("noise", [0.0, 0.5])
def test_waypoint_controller_reaches_random_goals(name, noise):
    env = make_pointmaze_env(name, eval=False)  # random goal and start cell at each reset
    controller = WaypointController.for_env(env)
    rng = np.random.default_rng(0)
    episodes, successes = 10, 0
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        for _ in range(MAZES[name].max_episode_steps):
            action = np.clip(controller(obs) + noise * rng.standard_normal(2), -1, 1)
            obs, _, _, _, info = env.step(action)
            if info["success"]:
                successes += 1
                break
    assert successes / episodes >= MIN_SUCCESS_RATE


@pytest.mark.parametrize("name", sorted(MAZES))
def test_eval_env_has_fixed_goal_and_random_starts(name):
    env = make_pointmaze_env(name, eval=True, seed=0)
    maze, task = env.unwrapped.maze, MAZES[name]
    centre = maze.cell_rowcol_to_xy(np.asarray(task.goal_cell))
    starts = set()
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        assert np.abs(obs["desired_goal"] - centre).max() <= 0.25 + 1e-9
        starts.add(tuple(maze.cell_xy_to_rowcol(obs["achieved_goal"])))
    assert len(starts) >= 3 and tuple(task.goal_cell) not in starts
    assert env.spec.max_episode_steps == task.max_episode_steps
    # continuing task: the goal stays and nothing terminates, the reward counts steps near it
    assert env.unwrapped.continuing_task and not env.unwrapped.reset_target


def _current_dict_observation(torchrl_env) -> dict:
    """The Dict observation the wrapped gymnasium env would return for its current state."""
    sim = torchrl_env.base_env._env.unwrapped
    return sim._get_obs(np.concatenate([sim.data.qpos, sim.data.qvel]))


def test_flattened_observation_matches_the_eval_env():
    name = "maze2d-medium"
    torchrl_env = make_pointmaze_torchrl_env(name, eval=True, seed=5)
    space = torchrl_env.base_env._env.observation_space
    assert observation_keys(space) == [("observation",), ("achieved_goal",), ("desired_goal",)]
    assert set(torchrl_env.observation_spec.keys()) == {"observation"}
    td = torchrl_env.reset()
    for step in range(4):
        obs = _current_dict_observation(torchrl_env)
        expected = flatten_observation(obs, space)
        assert td["observation"].dtype == torch.float32 and td["observation"].shape == (8,)
        np.testing.assert_array_equal(td["observation"].numpy(), expected)
        np.testing.assert_array_equal(expected, np.concatenate([obs["observation"], obs["achieved_goal"],
                                                                obs["desired_goal"]]).astype(np.float32))
        td = torchrl_env.step(td.set("action", torch.tensor([0.3, -0.2])))["next"]
    assert td["observation"][2:4].abs().sum() > 0  # it did move


def test_flatten_order_for_nested_and_stacked_observations():
    space = spaces.Dict({"desired_goal": spaces.Dict({"kettle": spaces.Box(-1, 1, (2,)), "bottom": spaces.Box(-1, 1, (1,))}),
                         "extra": spaces.Box(-1, 1, (1,)), "observation": spaces.Box(-1, 1, (3,)),
                         "achieved_goal": spaces.Dict({"kettle": spaces.Box(-1, 1, (2,)), "bottom": spaces.Box(-1, 1, (1,))})})
    assert observation_keys(space) == [("observation",), ("achieved_goal", "bottom"), ("achieved_goal", "kettle"),
                                       ("desired_goal", "bottom"), ("desired_goal", "kettle"), ("extra",)]
    T = 4
    obs = {"observation": np.full((T, 3), 1.0), "achieved_goal": {"kettle": np.full((T, 2), 3.0), "bottom": np.full((T, 1), 2.0)},
           "desired_goal": {"kettle": np.full((T, 2), 5.0), "bottom": np.full((T, 1), 4.0)}, "extra": np.full((T, 1), 6.0)}
    flat = flatten_observation(obs, space)
    assert flat.shape == (T, 10) and flat.dtype == np.float32
    assert flat[0].tolist() == [1, 1, 1, 2, 3, 3, 4, 5, 5, 6]
    assert flatten_observation({k: v[0] if not isinstance(v, dict) else {s: a[0] for s, a in v.items()}
                                for k, v in obs.items()}, space).tolist() == flat[0].tolist()


def test_torchrl_env_works_in_a_serial_env():
    from functools import partial

    from torchrl.envs import SerialEnv

    env = SerialEnv(2, partial(make_pointmaze_torchrl_env, "maze2d-umaze"))
    rollout = env.rollout(5)
    assert rollout["observation"].shape == (2, 5, 8)
    env.close()


# ------------------------------------------------------------------ references
def test_normalized_score():
    assert normalized_score(13.13, 13.13, 277.39) == 0.0
    assert normalized_score(277.39, 13.13, 277.39) == pytest.approx(100.0)
    np.testing.assert_allclose(normalized_score(np.array([0.0, 5.0]), 0.0, 10.0), [0.0, 50.0])
    assert torch.allclose(normalized_score(torch.tensor([2.0]), 0.0, 4.0), torch.tensor([50.0]))
    with pytest.raises(ValueError):
        normalized_score(1.0, 2.0, 2.0)


def test_d4rl_reference_lookup():
    assert d4rl_reference_scores("hopper-medium-replay-v2") == D4RL_REF_SCORES["hopper"] == (-20.272305, 3234.3)
    assert d4rl_reference_scores("maze2d-umaze-v1") == (23.85, 161.86)
    assert d4rl_reference_scores("maze2d-large-dense-v1") == D4RL_REF_SCORES["maze2d-large-dense"]
    assert d4rl_reference_scores("antmaze-umaze-diverse-v2") == (0.0, 1.0)
    assert d4rl_reference_scores("kitchen-mixed-v0") == (0.0, 4.0)
    assert d4rl_reference_scores("halfcheetah-medium-v2") == (-280.178953, 12135.0)
    with pytest.raises(KeyError, match="known envs"):
        d4rl_reference_scores("pong-v0")


# ------------------------------------------------------------------ generator
def test_generate_reuses_unless_forced(tmp_path, capsys):
    path = maze2d.generate("maze2d-medium", steps=700, root=tmp_path, seed=0, ref_episodes=1, progress=False)
    assert path == tmp_path / "torchrl_lpt" / "maze2d-medium-v0"
    meta_file = path / "data" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    assert meta["total_steps"] == 700 and meta["torchrl_lpt"]["seed"] == 0
    assert meta["torchrl_lpt"]["observation_keys"] == ["observation", "achieved_goal", "desired_goal"]
    assert "return mean" in capsys.readouterr().out
    maze2d.generate("maze2d-medium", steps=900, root=tmp_path, seed=1, ref_episodes=1, progress=False)
    assert "reusing" in capsys.readouterr().out and json.loads(meta_file.read_text()) == meta
    maze2d.generate("maze2d-medium", steps=900, root=tmp_path, seed=1, ref_episodes=1, progress=False, force=True)
    meta = json.loads(meta_file.read_text())
    assert meta["total_steps"] == 900 and meta["torchrl_lpt"]["seed"] == 1


def test_generation_is_seeded():
    a, _ = maze2d.rollout("maze2d-umaze", 400, seed=3, progress=False)
    b, _ = maze2d.rollout("maze2d-umaze", 400, seed=3, progress=False)
    c, _ = maze2d.rollout("maze2d-umaze", 400, seed=4, progress=False)
    assert all(np.array_equal(x["actions"], y["actions"]) for x, y in zip(a, b))
    assert not np.array_equal(a[0]["actions"], c[0]["actions"])


def test_registry():
    assert {"maze2d-umaze", "maze2d-medium", "maze2d-large", "connect-four"} <= set(GENERATORS)
    assert get_generator("maze2d-large") is maze2d
    assert set(maze2d.DEFAULT_STEPS.values()) == {1_000_000, 2_000_000, 4_000_000}
    with pytest.raises(KeyError, match="available"):
        get_generator("maze3d")


def test_registered_but_missing_module_is_explained(monkeypatch):
    monkeypatch.setitem(GENERATORS, "later", "torchrl_lpt.generators.not_written_yet")
    with pytest.raises(ModuleNotFoundError, match="does not exist"):
        get_generator("later")
