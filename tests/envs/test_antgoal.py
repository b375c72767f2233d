"""The goal-reaching Ant (torchrl_lpt.envs.antgoal): observation, reward, goals and termination as documented."""
import gymnasium as gym
import numpy as np
import pytest

from torchrl_lpt.envs.antgoal import ENV_ID, SUCCESS_RADIUS, AntGoalEnv, register


def _ant(env):
    return env.maze_env.ant_env


def _move_ant(env, xy, z=None):
    ant = _ant(env)
    qpos = ant.data.qpos.copy()
    qpos[:2] = xy
    if z is not None:
        qpos[2] = z
    ant.set_state(qpos, np.zeros_like(ant.data.qvel))


def test_the_observation_is_the_ant_then_the_goal_relative_to_it():
    env = AntGoalEnv()
    obs, info = env.reset(seed=0)
    assert obs.shape == (29,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    xy = _ant(env).data.qpos[:2]
    np.testing.assert_allclose(obs[-2:], env.goal - xy, atol=1e-5)
    assert 1.0 - 1e-6 <= info["distance"] <= 6.0 + 1e-6
    np.testing.assert_allclose(obs[0], _ant(env).data.qpos[2], atol=1e-5)  # the torso height comes first
    lo, hi = env._bounds
    goals = []
    for seed in range(20):  # goals inside the arena, at the asked distance, and they differ by seed
        obs, info = env.reset(seed=seed)
        assert np.all(env.goal >= lo) and np.all(env.goal <= hi) and 1.0 - 1e-6 <= info["distance"] <= 6.0 + 1e-6
        goals.append(env.goal.copy())
    assert len({tuple(np.round(g, 3)) for g in goals}) == 20
    obs_a, _ = env.reset(seed=3)
    obs_b, _ = AntGoalEnv().reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)  # a seed fixes the start and the goal


def test_the_reward_is_progress_per_second_plus_staying_healthy_minus_the_control_cost():
    env = AntGoalEnv(ctrl_cost=0.05, healthy_reward=1.0)
    env.reset(seed=1)
    before = np.linalg.norm(env.goal - _ant(env).data.qpos[:2])
    action = np.full(8, 0.5)
    obs, reward, terminated, truncated, info = env.step(action)
    after = np.linalg.norm(env.goal - _ant(env).data.qpos[:2])
    assert not info["success"] and not terminated
    np.testing.assert_allclose(reward, (before - after) / 0.05 + 1.0 - 0.05 * 8 * 0.25, rtol=1e-6)
    assert info["distance"] == pytest.approx(after)


def test_reaching_the_goal_pays_the_bonus_and_draws_the_next_goal():
    env = AntGoalEnv(goal_bonus=10.0, ctrl_cost=0.0, healthy_reward=0.0)
    env.reset(seed=2)
    goal = env.goal.copy()
    _move_ant(env, goal + [0.1, 0.0])
    env._distance = float(np.linalg.norm(goal - _ant(env).data.qpos[:2]))
    obs, reward, terminated, _, info = env.step(np.zeros(8))
    xy = _ant(env).data.qpos[:2]
    assert info["success"] and info["goals_reached"] == 1 and np.linalg.norm(goal - xy) <= SUCCESS_RADIUS
    assert reward > 5.0 and not terminated
    assert not np.allclose(env.goal, goal) and 1.0 - 1e-6 <= np.linalg.norm(env.goal - xy) <= 6.0 + 1e-6
    np.testing.assert_allclose(obs[-2:], env.goal - xy, atol=1e-5)  # the observation shows the new goal
    np.testing.assert_allclose(env.maze_env.goal, env.goal)  # the maze env's own success reads it too


def test_an_unhealthy_torso_height_ends_the_episode_and_the_registered_env_has_a_time_limit():
    env = AntGoalEnv()
    env.reset(seed=0)
    _move_ant(env, _ant(env).data.qpos[:2], z=1.5)  # above the healthy range (it falls 1 cm in a step)
    before = env._distance = float(np.linalg.norm(env.goal - _ant(env).data.qpos[:2]))
    _, reward, terminated, truncated, info = env.step(np.zeros(8))
    assert terminated and not truncated
    np.testing.assert_allclose(reward, (before - info["distance"]) / 0.05, rtol=1e-6)  # no healthy reward
    register()
    made = gym.make(ENV_ID)
    assert made.spec.max_episode_steps == 500
    obs, _ = made.reset(seed=0)
    assert obs.shape == (29,)
    with pytest.raises(ValueError, match="goal_distance"):
        AntGoalEnv(goal_distance=(3.0, 1.0))
