"""A goal-reaching Ant: the task of the behaviour policy behind AntMaze data (D4RL's recipe, issue #32).

D4RL made its AntMaze datasets with a goal-reaching Ant policy driven through the maze by waypoints. This
env is what that policy learns, on gymnasium-robotics' ``AntMaze_Open-v5`` (an open arena of 3 x 5 free
cells of 4 m, no inner walls): each episode starts where the maze puts the ant and draws a goal
``goal_distance`` metres away, inside the arena.

* Observation ``[29]`` float32: the ant's 27 (``AntMaze``'s ``observation`` without contact forces: torso
  height, orientation, joint angles, then the velocities), then goal minus the ant's ``(x, y)`` (world
  frame). A waypoint driver gives the same policy the next waypoint as its goal.
* Reward: progress towards the goal per second (distance before minus after, over ``dt`` = 0.05 s), plus
  ``healthy_reward`` per step the torso is in ``healthy_z`` (Ant-v5's 1.0: without it every step costs
  control and the quickest way out, flipping over, is what SAC learns first), minus
  ``ctrl_cost * |a|^2``, plus ``goal_bonus`` when the ant comes within 0.45 m of the goal (AntMaze's
  success radius); a new goal is then drawn and the episode goes on, as a driver moves on to the next
  waypoint. ``info``: ``success`` (a goal reached at this step), ``goals_reached``, ``distance``.
* Terminated when the torso leaves ``healthy_z`` (Ant-v5's healthy range, 0.2-1.0 m: a flipped ant does not
  get up); truncated at 500 steps (the registered ``TimeLimit``).

``gym.make(ENV_ID)`` after :func:`register` (``torchrl_lpt.generators.sac.make_env`` calls it), so that
``python -m torchrl_lpt.generators.sac --env torchrl_lpt/AntGoal-v0`` trains the policy.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["AntGoalEnv", "ENV_ID", "register", "SUCCESS_RADIUS"]

ENV_ID = "torchrl_lpt/AntGoal-v0"
SUCCESS_RADIUS = 0.45  # gymnasium-robotics' MazeEnv: info["success"] within this distance of the goal
MAX_EPISODE_STEPS = 500
_WALL_MARGIN = 0.75  # goals stay this far from the arena's walls (the ant's legs span ~0.5 m)


def register() -> None:
    """Register :data:`ENV_ID` with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point=f"{__name__}:AntGoalEnv", max_episode_steps=MAX_EPISODE_STEPS)


class AntGoalEnv(gym.Env):
    """The goal-reaching Ant of the module docstring.

    Args:
        goal_distance: ``(low, high)`` metres from the ant at which a goal is drawn (uniform distance and
            direction; a draw outside the arena is drawn again).
        goal_bonus: reward for reaching a goal.
        ctrl_cost: weight of ``|a|^2`` in the reward.
        healthy_z: the torso heights (m) outside which the episode ends.
        healthy_reward: reward for each step that does not end the episode.
    """

    metadata = {"render_modes": []}

    def __init__(self, goal_distance: tuple[float, float] = (1.0, 6.0), goal_bonus: float = 10.0,
                 ctrl_cost: float = 0.05, healthy_z: tuple[float, float] = (0.2, 1.0),
                 healthy_reward: float = 1.0):
        import gymnasium_robotics

        low, high = goal_distance
        if not 0 < low <= high:
            raise ValueError(f"goal_distance must be (low, high) with 0 < low <= high, got {goal_distance}")
        if not healthy_z[0] < healthy_z[1]:
            raise ValueError(f"healthy_z must be (low, high) with low < high, got {healthy_z}")
        gym.register_envs(gymnasium_robotics)
        self.maze_env = gym.make("AntMaze_Open-v5", continuing_task=True, reset_target=False,
                                 include_cfrc_ext_in_observation=False).unwrapped
        self.goal_distance, self.goal_bonus, self.ctrl_cost, self.healthy_z = (low, high), goal_bonus, ctrl_cost, \
            healthy_z
        self.healthy_reward = healthy_reward
        maze = self.maze_env.maze
        free = [maze.cell_rowcol_to_xy((i, j)) for i, row in enumerate(maze.maze_map) for j, c in enumerate(row)
                if c != 1]
        half = maze.maze_size_scaling / 2 - _WALL_MARGIN
        self._bounds = np.min(free, 0) - half, np.max(free, 0) + half  # the open arena is one rectangle
        self.dt = self.maze_env.ant_env.dt
        self.action_space = self.maze_env.action_space
        n_ant = self.maze_env.observation_space["observation"].shape[0]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n_ant + 2,), np.float32)
        self.goal = np.zeros(2)
        self._distance, self._reached = 0.0, 0

    def _draw_goal(self, xy: np.ndarray) -> np.ndarray:
        lo, hi = self._bounds
        for _ in range(1000):
            r = self.np_random.uniform(*self.goal_distance)
            angle = self.np_random.uniform(0, 2 * np.pi)
            goal = xy + r * np.array([np.cos(angle), np.sin(angle)])
            if np.all(goal >= lo) and np.all(goal <= hi):
                return goal
        return np.clip(xy, lo, hi)  # the ant outside the arena's inner rectangle (not from a reset): its clip

    def _set_goal(self, goal: np.ndarray) -> None:
        self.goal = goal
        self.maze_env.goal = goal  # what the maze env's own reward and success read
        self.maze_env.update_target_site_pos()

    def _obs(self, maze_obs: dict) -> np.ndarray:
        return np.concatenate([maze_obs["observation"], self.goal - maze_obs["achieved_goal"]]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        maze_obs, _ = self.maze_env.reset(seed=None if seed is None else int(seed))
        self._set_goal(self._draw_goal(maze_obs["achieved_goal"]))
        self._distance, self._reached = float(np.linalg.norm(self.goal - maze_obs["achieved_goal"])), 0
        return self._obs(maze_obs), {"success": False, "goals_reached": 0, "distance": self._distance}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        maze_obs, _, _, _, _ = self.maze_env.step(action)
        xy = maze_obs["achieved_goal"]
        distance = float(np.linalg.norm(self.goal - xy))
        reward = (self._distance - distance) / self.dt - self.ctrl_cost * float(np.square(action).sum())
        success = distance <= SUCCESS_RADIUS
        if success:
            reward += self.goal_bonus
            self._reached += 1
            self._set_goal(self._draw_goal(xy))
            distance = float(np.linalg.norm(self.goal - xy))
        self._distance = distance
        z = float(self.maze_env.ant_env.data.qpos[2])
        terminated = not (self.healthy_z[0] <= z <= self.healthy_z[1])
        if not terminated:
            reward += self.healthy_reward
        info = {"success": success, "goals_reached": self._reached, "distance": distance}
        return self._obs(maze_obs), reward, terminated, False, info

    def close(self):
        self.maze_env.close()
