"""Maze2D on gymnasium-robotics ``PointMaze_*-v3``: evaluation envs and the waypoint controller.

D4RL's maze2d tasks are a point mass that must reach one fixed goal cell from a
random start cell. gymnasium-robotics ships the same mazes (``U_MAZE``,
``MEDIUM_MAZE``, ``LARGE_MAZE``) and dynamics; this module pins the D4RL task on
top of them:

* evaluation env (``eval=True``): the goal is always D4RL's goal cell (plus the
  env's own uniform +-0.25 in-cell noise), starts are random free cells, the
  task is continuing (it never terminates; the reward counts every step spent
  within 0.45 of the goal) and episodes are truncated at 300 / 600 / 800 steps;
* data env (``eval=False``): the plain maze; the data generator
  (:mod:`torchrl_lpt.generators.maze2d`) chooses the controller's goals
  itself and never resets the agent.

The stitching probes (:data:`STITCH_MAZES`, ``maze2d-umaze-stitch``,
``maze2d-medium-stitch``; paper Sec. 4.3, Fig. 2) are the same mazes with the
evaluation start fixed to a start region (``start_cells``, marked ``"r"`` in the
evaluation map, so gymnasium-robotics draws every start there); their
generator never drives the point from the start region into the cells where
the reward can be earned (:func:`reward_cells`), so reaching the goal from the
start needs pieces of several trajectories.

:class:`WaypointController` is D4RL's expert: a planner over maze cells (BFS)
gives the next cell to enter, a PD controller follows it. It generates the
datasets and defines ``ref_max`` of the normalised score.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import gymnasium as gym
import numpy as np

__all__ = [
    "MAZES",
    "REWARD_RADIUS",
    "STITCH_MAZES",
    "MazeTask",
    "WaypointController",
    "eval_maze_map",
    "make_pointmaze_env",
    "make_pointmaze_torchrl_env",
    "maze_task",
    "reward_cells",
]

# gymnasium-robotics' sparse reward: 1 within this distance of the goal (hard-coded in MazeEnv.compute_reward).
REWARD_RADIUS = 0.45


@dataclass(frozen=True)
class MazeTask:
    """One D4RL maze2d task on gymnasium-robotics.

    Attributes:
        env_id: the gymnasium-robotics env id holding the maze layout and dynamics.
        goal_cell: ``(row, col)`` of D4RL's fixed evaluation goal in the maze map.
        max_episode_steps: evaluation horizon (D4RL: 300 / 600 / 800); also the
            longest trajectory the generator records.
        dataset_steps: size of the D4RL dataset (1M / 2M / 4M transitions).
        start_cells: ``(row, col)`` cells the evaluation episodes start in (the
            stitching probes' start region); ``None``: any free cell but the goal's (D4RL).
    """

    env_id: str
    goal_cell: tuple[int, int]
    max_episode_steps: int
    dataset_steps: int
    start_cells: tuple[tuple[int, int], ...] | None = None


# Goal cells are the 'G' of D4RL's maze2d maze specs (umaze row 1 col 1, medium
# row 6 col 6, large row 7 col 9); the layouts are identical to gymnasium-robotics' maps.
MAZES: dict[str, MazeTask] = {
    "maze2d-umaze": MazeTask("PointMaze_UMaze-v3", (1, 1), 300, 1_000_000),
    "maze2d-medium": MazeTask("PointMaze_Medium-v3", (6, 6), 600, 2_000_000),
    "maze2d-large": MazeTask("PointMaze_Large-v3", (7, 9), 800, 4_000_000),
}


# Stitching probes: the start region is the maze's far end from the goal (umaze: the other
# tip of the U, 6 cells from the goal; medium: the top-left dead-end block, 8-10 cells from it).
STITCH_MAZES: dict[str, MazeTask] = {
    "maze2d-umaze-stitch": replace(MAZES["maze2d-umaze"], start_cells=((3, 1),)),
    "maze2d-medium-stitch": replace(MAZES["maze2d-medium"], start_cells=((1, 1), (1, 2), (2, 1), (2, 2))),
}


def maze_task(name: str) -> MazeTask:
    """The task of a maze name, one of :data:`MAZES` or :data:`STITCH_MAZES`."""
    task = MAZES.get(name) or STITCH_MAZES.get(name)
    if task is None:
        raise KeyError(f"unknown maze {name!r}; expected one of {sorted(MAZES) + sorted(STITCH_MAZES)}")
    return task


def reward_cells(maze, goal_cell: tuple[int, int], goal_noise: float) -> list[tuple[int, int]]:
    """The free cells in which the sparse reward can be earned, ``(row, col)`` in row-major order.

    The goal is the centre of ``goal_cell`` plus a uniform offset of at most
    ``goal_noise`` per axis (maze units); the reward is earned within
    :data:`REWARD_RADIUS` of it. A cell counts when its square comes within that
    radius of the square of possible goals: the goal cell and its free
    8-neighbours for PointMaze's noise 0.25 and cells of size 1.
    """
    size = maze.maze_size_scaling
    centre = maze.cell_rowcol_to_xy(np.asarray(goal_cell))
    cells = []
    for row, line in enumerate(maze.maze_map):
        for col, cell in enumerate(line):
            if cell == 1:
                continue
            # per-axis gap between the cell's square and the square of possible goals
            offset = np.abs(maze.cell_rowcol_to_xy(np.asarray((row, col))) - centre)
            gap = np.maximum(offset - size / 2 - goal_noise, 0.0)
            if np.linalg.norm(gap) <= REWARD_RADIUS:
                cells.append((row, col))
    return cells


def _register() -> None:
    # Inside the factory so that ParallelEnv workers (fresh processes) can build the env.
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def eval_maze_map(name: str) -> list[list[int | str]]:
    """The maze map of ``name`` with D4RL's goal cell marked ``"g"`` (and a probe's start cells ``"r"``).

    With one ``"g"`` cell and no ``"r"`` cell, gymnasium-robotics always puts the
    goal there and draws starts from the other free cells; with ``"r"`` cells it
    draws starts uniformly among them.
    """
    from gymnasium_robotics.envs.maze import maps

    task = maze_task(name)
    base = {"PointMaze_UMaze-v3": maps.U_MAZE, "PointMaze_Medium-v3": maps.MEDIUM_MAZE,
            "PointMaze_Large-v3": maps.LARGE_MAZE}[task.env_id]
    maze_map = [list(row) for row in base]
    row, col = task.goal_cell
    if maze_map[row][col] != 0:
        raise ValueError(f"goal cell {task.goal_cell} of {name!r} is not a free cell")
    maze_map[row][col] = maps.GOAL
    for row, col in task.start_cells or ():
        if maze_map[row][col] != 0:
            raise ValueError(f"start cell {(row, col)} of {name!r} is not a free cell other than the goal's")
        maze_map[row][col] = maps.RESET
    return maze_map


def make_pointmaze_env(name: str, *, eval: bool = True, seed: int | None = None, **kwargs) -> gym.Env:
    """Build the gymnasium env of a maze2d task.

    Args:
        name: ``"maze2d-umaze"``, ``"maze2d-medium"``, ``"maze2d-large"``, or a
            stitching probe (``"maze2d-umaze-stitch"``, ``"maze2d-medium-stitch"``).

    Keyword Args:
        eval: True for the evaluation env (fixed D4RL goal, random starts -- a
            probe's: in its start cells --, sparse reward, truncated at the task
            horizon); False for the plain maze
            (random goals, gymnasium-robotics' registered time limit; the
            generator steps ``env.unwrapped`` and cuts trajectories itself).
        seed: seeds the env's RNG (one ``reset(seed=seed)``) and its action space.
        **kwargs: forwarded to ``gym.make`` (e.g. ``render_mode``).

    Returns:
        a ``gymnasium.Env`` with Dict observations ``observation`` ``[4]`` (x, y,
        vx, vy), ``achieved_goal`` ``[2]``, ``desired_goal`` ``[2]`` and actions
        ``[2]`` in ``[-1, 1]``.
    """
    _register()
    task = maze_task(name)
    options = dict(reward_type="sparse", continuing_task=True, reset_target=False)
    if eval:
        options.update(maze_map=eval_maze_map(name), max_episode_steps=task.max_episode_steps)
    options.update(kwargs)
    env = gym.make(task.env_id, **options)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def make_pointmaze_torchrl_env(name: str, *, eval: bool = True, seed: int | None = None, device=None, **kwargs):
    """The TorchRL version of :func:`make_pointmaze_env`, as the evaluation code uses it.

    Returns:
        a ``TransformedEnv`` over ``GymWrapper`` whose ``observation`` is the
        float32 ``[8]`` vector of :mod:`torchrl_lpt.data.flatten` (the same vector
        the datasets hold) and whose ``action`` is float32 ``[2]``.
    """
    from torchrl.envs import GymWrapper, TransformedEnv

    from ..data.flatten import flatten_transform

    env = make_pointmaze_env(name, eval=eval, seed=seed, **kwargs)
    return TransformedEnv(GymWrapper(env, device=device), flatten_transform(env.observation_space))


class WaypointController:
    """D4RL's maze2d expert: BFS over maze cells, then a PD controller to the next waypoint.

    While the point is not in the goal's cell, the waypoint is the centre of the
    next cell on a shortest (4-connected) cell path to the goal cell; in the goal
    cell it is the goal itself. The action is
    ``clip(p_gain * (waypoint - position) + d_gain * velocity, -1, 1)``.
    The controller has no state, so it recovers from noise that pushes the point
    off its path, and can be reused across episodes and goals.

    Args:
        maze: a gymnasium-robotics ``Maze`` (``env.unwrapped.maze``).

    Keyword Args:
        p_gain: proportional gain (D4RL: 10).
        d_gain: derivative gain on the velocity (D4RL: -1).

    Examples:
        >>> env = make_pointmaze_env("maze2d-umaze", seed=0)
        >>> policy = WaypointController(env.unwrapped.maze)
        >>> obs, _ = env.reset(seed=0)
        >>> policy(obs).shape
        (2,)
    """

    def __init__(self, maze, *, p_gain: float = 10.0, d_gain: float = -1.0):
        self.maze = maze
        self.p_gain = p_gain
        self.d_gain = d_gain
        grid = np.asarray([[cell == 1 for cell in row] for row in maze.maze_map])
        self._wall = grid
        self._free_cells = [tuple(int(v) for v in c) for c in np.argwhere(~grid)]
        self._free_set = set(self._free_cells)
        self._centres = np.stack([maze.cell_rowcol_to_xy(np.asarray(c)) for c in self._free_cells])
        self._distances: dict[tuple[int, int], dict[tuple[int, int], int]] = {}

    @classmethod
    def for_env(cls, env: gym.Env, **kwargs) -> "WaypointController":
        """The controller for a PointMaze env (wrapped or not)."""
        return cls(env.unwrapped.maze, **kwargs)

    @property
    def free_cells(self) -> list[tuple[int, int]]:
        """``(row, col)`` of every free cell, in row-major order."""
        return list(self._free_cells)

    def _neighbours(self, cell: tuple[int, int]):
        row, col = cell
        for d_row, d_col in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nxt = (row + d_row, col + d_col)
            if 0 <= nxt[0] < self._wall.shape[0] and 0 <= nxt[1] < self._wall.shape[1] and not self._wall[nxt]:
                yield nxt

    def _distance_to(self, goal_cell: tuple[int, int]) -> dict[tuple[int, int], int]:
        """BFS distance (in cells) from every reachable free cell to ``goal_cell``, cached."""
        if goal_cell not in self._distances:
            dist = {goal_cell: 0}
            queue = deque([goal_cell])
            while queue:
                cell = queue.popleft()
                for nxt in self._neighbours(cell):
                    if nxt not in dist:
                        dist[nxt] = dist[cell] + 1
                        queue.append(nxt)
            self._distances[goal_cell] = dist
        return self._distances[goal_cell]

    def _cell_of(self, xy: np.ndarray) -> tuple[int, int]:
        cell = tuple(int(v) for v in self.maze.cell_xy_to_rowcol(xy))
        if cell in self._free_set:
            return cell
        # On a wall's boundary (rounding): take the nearest free cell.
        return self._free_cells[int(np.argmin(np.linalg.norm(self._centres - xy, axis=-1)))]

    def cells_of(self, xy: np.ndarray) -> np.ndarray:
        """``(row, col)`` of the free cell of each position, ``[N, 2]`` int64 for ``xy`` ``[N, 2]``.

        The vectorised form of the lookup :meth:`waypoint` uses (the maze's
        ``cell_xy_to_rowcol``, and the nearest free cell for a position on a wall's boundary).
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        scale = self.maze.maze_size_scaling
        rows = np.floor((self.maze.y_map_center - xy[:, 1]) / scale).astype(np.int64)
        cols = np.floor((xy[:, 0] + self.maze.x_map_center) / scale).astype(np.int64)
        inside = (rows >= 0) & (rows < self._wall.shape[0]) & (cols >= 0) & (cols < self._wall.shape[1])
        free = inside.copy()
        free[inside] = ~self._wall[rows[inside], cols[inside]]
        cells = np.stack([rows, cols], axis=-1)
        if not free.all():
            nearest = np.argmin(np.linalg.norm(self._centres[None] - xy[~free, None], axis=-1), axis=-1)
            cells[~free] = np.asarray(self._free_cells)[nearest]
        return cells

    def _next_cell(self, cell: tuple[int, int], goal_cell: tuple[int, int]) -> tuple[int, int]:
        dist = self._distance_to(goal_cell)
        if cell not in dist:
            raise ValueError(f"cell {cell} cannot reach the goal cell {goal_cell} in this maze")
        return min(self._neighbours(cell), key=lambda c: dist.get(c, np.inf))

    def cell_path(self, cell: tuple[int, int], goal_cell: tuple[int, int]) -> list[tuple[int, int]]:
        """The cells the controller plans to pass from ``cell`` to ``goal_cell``, both included.

        The waypoints of :meth:`waypoint` in order: one shortest 4-connected cell
        path, with the controller's tie-breaking among equally short ones.
        """
        cell, goal_cell = tuple(cell), tuple(goal_cell)
        path = [cell]
        while path[-1] != goal_cell:
            path.append(self._next_cell(path[-1], goal_cell))
        return path

    def waypoint(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The point to steer to, ``[2]``: the next cell's centre, or ``goal`` in the goal's cell."""
        cell, goal_cell = self._cell_of(position), self._cell_of(goal)
        if cell == goal_cell:
            return np.asarray(goal, dtype=np.float64)
        return self.maze.cell_rowcol_to_xy(np.asarray(self._next_cell(cell, goal_cell)))

    def action(self, position: np.ndarray, velocity: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """PD action ``[2]`` (float32, in ``[-1, 1]``) towards the current waypoint."""
        error = self.waypoint(position, goal) - position
        return np.clip(self.p_gain * error + self.d_gain * velocity, -1.0, 1.0).astype(np.float32)

    def __call__(self, observation: dict) -> np.ndarray:
        """Act on a PointMaze Dict observation, steering to its ``desired_goal``."""
        state = observation["observation"]
        return self.action(state[:2], state[2:4], observation["desired_goal"])
