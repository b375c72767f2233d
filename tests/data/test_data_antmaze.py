"""AntMaze datasets (torchrl_lpt.generators.antmaze): the waypoint driver, where trajectories end, the rewards,
the layout the reader and the evaluation env expect.

No goal-reaching Ant is shipped yet, so an untrained actor (random weights) in a policy folder of the
export's layout stands in for it: it does not reach goals, so reaching one is made by moving the ant.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchrl_lpt.data import TrajectoryDataset, minari_io
from torchrl_lpt.envs.antgoal import ENV_ID
from torchrl_lpt.envs.pointmaze import WaypointController
from torchrl_lpt.generators import antmaze
from torchrl_lpt.generators.sac import load_snapshot, make_actor, snapshot_actor


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    folder = tmp_path_factory.mktemp("antgoal")
    torch.manual_seed(0)
    actor = make_actor(29, [-1.0] * 8, [1.0] * 8, hidden=(16, 16))
    torch.save(snapshot_actor(actor, env_id=ENV_ID, hidden=(16, 16), env_steps=0, updates=0),
               folder / "step_0000000.pt")
    (folder / "index.json").write_text(json.dumps({
        "env_id": ENV_ID, "medium": "step_0000000.pt", "medium_eval_return": 0.0,
        "snapshots": [{"file": "step_0000000.pt", "env_steps": 0}]}))
    return folder


def _move_ant(env, xy):
    ant = env.unwrapped.ant_env
    qpos = ant.data.qpos.copy()
    qpos[:2] = xy
    ant.set_state(qpos, np.zeros_like(ant.data.qvel))


def test_the_driver_gives_the_policy_the_next_waypoint_relative_to_the_ant(policies):
    env = antmaze.make_antmaze_env("antmaze-umaze")
    obs, _ = env.reset(seed=0)
    maze = env.unwrapped.maze
    actor, _ = load_snapshot(policies / "step_0000000.pt")
    driver = antmaze.WaypointAnt(maze, actor)
    xy, goal = obs["achieved_goal"], obs["desired_goal"]
    start_cell = tuple(int(v) for v in maze.cell_xy_to_rowcol(xy))
    assert start_cell == (3, 1)  # the reset tip of the U; the goal is at the other tip
    x = driver.policy_input(obs["observation"], xy, goal)
    assert x.shape == (29,) and x.dtype == np.float32
    np.testing.assert_allclose(x[:27], obs["observation"], rtol=1e-6)
    np.testing.assert_allclose(x[27:], maze.cell_rowcol_to_xy(np.array([3, 2])) - xy, rtol=1e-5)  # next cell
    path = WaypointController(maze).cell_path(start_cell, tuple(int(v) for v in maze.cell_xy_to_rowcol(goal)))
    assert path == [(3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]  # the whole U
    _move_ant(env, goal + [0.3, 0.0])  # in the goal's cell the waypoint is the goal itself
    x = driver.policy_input(obs["observation"], goal + [0.3, 0.0], goal)
    np.testing.assert_allclose(x[27:], [-0.3, 0.0], atol=1e-6)
    quiet, noisy = (antmaze.WaypointAnt(maze, actor, action_noise=s, rng=np.random.default_rng(0)) for s in (0, 5))
    torch.manual_seed(0)
    a = quiet([obs, obs], [goal, goal])
    assert a.shape == (2, 8) and np.all(np.abs(a) <= 1)
    assert np.all(np.abs(noisy([obs], [goal])) <= 1)  # noise is clipped to the action space
    with pytest.raises(ValueError, match="action_noise"):
        antmaze.WaypointAnt(maze, actor, action_noise=-1)


@pytest.mark.parametrize("name", antmaze.NAMES)
def test_a_trajectory_ends_at_the_evaluation_goal_with_return_one(name, policies):
    env = antmaze.make_antmaze_env(name)
    goal_cell = env.unwrapped.maze.cell_rowcol_to_xy(np.array([1, 1]))
    stream = antmaze._Stream(name, env, goal_cell, seed=1, rng=np.random.default_rng(0))
    first_goal = stream.eval_goal.copy()
    assert np.linalg.norm(first_goal - goal_cell) <= 1.0 + 1e-9  # the goal cell plus the env's in-cell noise
    for _ in range(3):
        assert stream.step(np.zeros(8, np.float32)) is None
    _move_ant(env, first_goal + [0.2, 0.0])
    ep = stream.step(np.zeros(8, np.float32))
    assert ep is not None and len(ep["rewards"]) == 4
    np.testing.assert_array_equal(ep["rewards"], [0, 0, 0, 1])
    assert ep["terminations"].tolist() == [False] * 3 + [True] and not ep["truncations"].any()
    obs = ep["observations"]
    assert obs["observation"].shape == (5, 27) and obs["achieved_goal"].shape == (5, 2)
    np.testing.assert_allclose(obs["desired_goal"], np.broadcast_to(first_goal, (5, 2)))  # the goal rewarded
    assert np.linalg.norm(obs["achieved_goal"][-1] - first_goal) <= antmaze.SUCCESS_RADIUS
    assert len(stream.buffer["observations"]) == 1 and stream.buffer["actions"] == []  # reset, a new one begins
    if name == "antmaze-umaze-diverse":  # sent elsewhere: reaching the goal it was sent to ends it, reward 0
        _move_ant(env, stream.goal)
        ep = stream.step(np.zeros(8, np.float32))
        far = np.linalg.norm(stream.goal - goal_cell) > 2  # (a draw near the evaluation goal would also pay)
        assert ep is not None and ep["truncations"][-1] and (not far or ep["rewards"].sum() == 0)


def test_generate_writes_the_layout_the_reader_and_the_evaluation_env_expect(policies, tmp_path):
    path = antmaze.generate("antmaze-umaze-diverse", steps=1500, root=tmp_path, policy_dir=policies, n_envs=3,
                            progress=False)
    ds_id = antmaze.dataset_id("antmaze-umaze-diverse")
    meta = minari_io.read_metadata(ds_id, tmp_path)
    settings = meta["torchrl_lpt"]
    assert path.is_dir() and settings["steps"] == 1500 and settings["policy"] == "step_0000000.pt"
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (0.0, 1.0)
    ds = TrajectoryDataset.from_minari(ds_id, root=tmp_path)
    assert int(ds.lengths.sum()) == 1500 and ds.obs_dim == 31  # observation 27, achieved (x, y), desired (x, y)
    returns = ds.returns.double().numpy()
    assert set(np.unique(returns)) <= {0.0, 1.0} and int(ds.lengths.max()) <= antmaze.MAX_EPISODE_STEPS
    assert settings["trajectories"] == len(ds) and settings["success_fraction"] == pytest.approx(returns.mean())
    import minari
    with minari_io.minari_root(tmp_path):
        eval_env = minari.load_dataset(ds_id).recover_environment(eval_env=True)
    assert eval_env.spec.max_episode_steps == 700 and not eval_env.unwrapped.continuing_task
    assert eval_env.observation_space["observation"].shape == (27,)


def test_the_rollout_is_deterministic_given_the_seed(policies):
    actor, _ = load_snapshot(policies / "step_0000000.pt")
    a, b, c = (antmaze.rollout("antmaze-umaze", 40, actor, seed=s, n_envs=2, progress=False) for s in (0, 0, 1))
    assert len(a) == 2 and [len(ep["actions"]) for ep in a] == [20, 20]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["actions"], y["actions"])
        np.testing.assert_array_equal(x["observations"]["observation"], y["observations"]["observation"])
    assert not np.allclose(a[0]["actions"], c[0]["actions"])


def test_without_a_shipped_policy_generate_says_how_to_train_one(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="(?s)torchrl_lpt/AntGoal-v0.*--medium"):
        antmaze.generate("antmaze-umaze", steps=10, root=tmp_path, policy_dir=tmp_path / "none")
    with pytest.raises(KeyError, match="antmaze-umaze"):
        antmaze.generate("antmaze-large", steps=10, root=tmp_path)
    assert not (tmp_path / "torchrl_lpt").exists()
