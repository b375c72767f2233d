"""Maze2D datasets (``maze2d-umaze``, ``maze2d-medium``, ``maze2d-large``), D4RL's recipe on gymnasium-robotics.

The recipe (D4RL, ``scripts/generation/generate_maze2d_datasets.py``):

1. one point mass, reset once; the :class:`~torchrl_lpt.envs.pointmaze.WaypointController`
   (BFS over cells + PD, optional Gaussian action noise, then clipped to
   ``[-1, 1]``) drives it to a goal drawn uniformly among the free cells (cell
   centre + uniform in-cell noise);
2. once within ``reach_threshold`` of that goal, the trajectory ends and a new
   goal is drawn, without resetting the agent; a trajectory is also cut at the
   task horizon (300 / 600 / 800 steps), and the last one at the requested size;
3. rewards are relabelled against the *evaluation* goal, D4RL's fixed goal cell
   (plus the evaluation env's own in-cell noise, drawn per trajectory and stored
   as ``desired_goal``), with the evaluation env's own ``compute_reward``: 1 within
   0.45 of the goal, else 0 (gymnasium-robotics; D4RL used 0.5).

So the controller's goals are mostly elsewhere, returns are mostly small and
high returns are rare, the stitching setting of the paper (Sec. 4.3).
Trajectories end truncated (never terminated): the task is continuing.

Stitching probes (``maze2d-umaze-stitch``, ``maze2d-medium-stitch``; paper
Fig. 2): the evaluation env starts in a start region
(:data:`~torchrl_lpt.envs.pointmaze.STITCH_MAZES`), and no trajectory of the
data goes from there to the goal:

4. each goal is drawn uniformly among the cells whose planned cell path from
   the point's current cell (:meth:`~torchrl_lpt.envs.pointmaze.WaypointController.cell_path`)
   does not contain both a start cell and a cell where the reward can be earned
   (:func:`~torchrl_lpt.envs.pointmaze.reward_cells`); so "start region ->
   middle" and "middle -> goal" trajectories exist, "start region -> goal" does not;
5. a guard: a trajectory that still visits a start cell and earns a reward
   (action noise carrying the point off its path) is discarded, counted in the
   metadata (``stitch.dropped_trajectories``), and does not count towards the size.

The metadata's ``stitch`` entry records :func:`stitching_pieces`: the fewest
trajectories whose pieces chain from the start region to a reward (2 when the
data can be stitched, ``None`` when it cannot).

The dataset id is ``torchrl_lpt/<name>-v0``; its metadata holds the reference
scores (``ref_min_score``: random policy, ``ref_max_score``: the controller, on
the evaluation env) and, under ``"torchrl_lpt"``, every generator setting, the
seed, the return statistics and the measured throughput.
"""
from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
from tqdm.auto import tqdm

from ..envs.pointmaze import (MAZES, REWARD_RADIUS, STITCH_MAZES, WaypointController, make_pointmaze_env,
                               maze_task, reward_cells)
from ..data import minari_io
from ..data.flatten import observation_keys
from ..data.references import LPT_RETURN_SCALES
from .scoring import reference_scores

__all__ = ["DEFAULT_STEPS", "RolloutStats", "allowed_targets", "dataset_id", "generate", "rollout",
           "stitching_pieces"]

DEFAULT_STEPS = {name: task.dataset_steps for name, task in {**MAZES, **STITCH_MAZES}.items()}
DATASET_VERSION = 0
REF_EPISODES = 100  # D4RL's count
REF_SEED = 0  # fixed across datasets so that their references compare
# Generator defaults, recorded in each dataset's metadata.
ACTION_NOISE = 0.5  # std of the Gaussian added to the controller's action (D4RL's --noisy)
TARGET_NOISE = 0.25  # half-width of the uniform in-cell offset of each goal (the env's position noise)
REACH_THRESHOLD = 0.1  # a goal counts as reached within this distance (D4RL's controller: 0.1)


def dataset_id(name: str) -> str:
    """The Minari id of a maze's dataset, ``torchrl_lpt/<name>-v0``."""
    maze_task(name)  # raises KeyError naming the mazes
    return f"torchrl_lpt/{name}-v{DATASET_VERSION}"


def _percent(count: int, total: int) -> str:
    """``count / total`` as a percentage that reads 0% or 100% only when it is exactly that."""
    if count in (0, total):
        return f"{100 * count // max(total, 1)}%"
    return f"{min(max(100 * count / total, 0.1), 99.9):.1f}%"


class RolloutStats(NamedTuple):
    """What :func:`rollout` counted besides the episodes.

    Attributes:
        reached: kept trajectories that ended at their own goal (not at a cut).
        dropped: stitching probes only: trajectories the guard discarded
            (they visited a start cell and earned a reward).
        dropped_steps: their transitions (not part of the dataset's size).
    """

    reached: int
    dropped: int = 0
    dropped_steps: int = 0


def allowed_targets(controller: WaypointController, start_cells, goal_cells) -> dict[tuple[int, int], np.ndarray]:
    """The probe's rule: for each free cell, the cells the controller may be sent to from there.

    Args:
        controller: the maze's waypoint controller (its :meth:`~WaypointController.cell_path` is the plan).
        start_cells, goal_cells: ``(row, col)`` cells of the start region and of the reward region.

    Returns:
        ``{cell: targets [n, 2] int}``: every free cell whose planned path from
        ``cell`` does not contain both a start cell and a goal cell, in row-major order.
    """
    start, goal = {tuple(c) for c in start_cells}, {tuple(c) for c in goal_cells}
    cells = controller.free_cells
    targets = {}
    for cell in cells:
        ok = [t for t in cells if not (start.intersection(p := controller.cell_path(cell, t)) and goal.intersection(p))]
        targets[cell] = np.asarray(ok, dtype=np.int64)
    return targets


def stitching_pieces(episodes: list[dict], controller: WaypointController, start_cells) -> int | None:
    """The fewest trajectories whose pieces chain from the start region to a reward.

    A chain: the first trajectory visits a start cell at some step; each next
    one visits a cell that the previous one visits at or after the step where the
    chain entered it, and is entered there; the last one earns a reward at or
    after its entry step. Positions are mapped to cells with
    :meth:`~WaypointController.cells_of`.

    Args:
        episodes: Minari episode buffers of a maze (``observations["observation"]`` ``[T+1, 4]``, ``rewards`` ``[T]``).
        start_cells: ``(row, col)`` cells of the start region.

    Returns:
        1 if one trajectory goes from the start region to a reward, 2 if two
        pieces are needed, ...; ``None`` if no chain reaches a reward.
    """
    n_rows, n_cols = np.asarray(controller.maze.maze_map).shape
    data = []
    for ep in episodes:
        cells = controller.cells_of(ep["observations"]["observation"][:, :2])
        # the reward of step t is judged on state t + 1: entered at state t, steps t.. can earn it
        data.append((cells[:, 0] * n_cols + cells[:, 1], np.append(np.asarray(ep["rewards"]) > 0, False)))
    level = np.full(n_rows * n_cols, np.inf)  # fewest pieces that reach each cell
    level[[r * n_cols + c for r, c in start_cells]] = 0
    for pieces in range(1, len(episodes) + 1):
        nxt = level.copy()
        for ids, rewarded in data:
            entry = np.flatnonzero(level[ids] <= pieces - 1)
            if entry.size == 0:
                continue
            t = entry[0]
            if rewarded[t:].any():
                return pieces
            nxt[ids[t:]] = np.minimum(nxt[ids[t:]], pieces)
        if np.array_equal(nxt, level):
            return None
        level = nxt
    return None


def _episode(states: list, actions: list, eval_goal: np.ndarray, target: np.ndarray, compute_reward) -> dict:
    """One Minari episode buffer from ``T+1`` point states ``[4]`` and ``T`` actions ``[2]``."""
    states = np.asarray(states, dtype=np.float64)  # [T+1, 4]
    n = len(actions)
    truncations = np.zeros(n, dtype=bool)
    truncations[-1] = True
    return {
        "observations": {
            "observation": states,
            "achieved_goal": states[:, :2].copy(),
            "desired_goal": np.tile(eval_goal, (n + 1, 1)),
        },
        "actions": np.asarray(actions, dtype=np.float32),
        # reward of step t is judged on the state it leads to, as in env.step
        "rewards": np.asarray(compute_reward(states[1:, :2], eval_goal[None], None), dtype=np.float64),
        "terminations": np.zeros(n, dtype=bool),
        "truncations": truncations,
        "infos": {"controller_goal": np.tile(target, (n + 1, 1))},
    }


def rollout(name: str, steps: int, *, seed: int = 0, action_noise: float = ACTION_NOISE,
            target_noise: float = TARGET_NOISE, reach_threshold: float = REACH_THRESHOLD,
            progress: bool = True) -> tuple[list[dict], RolloutStats]:
    """Run the recipe for ``steps`` transitions (a stitching probe: with rules 4 and 5 of the module docstring).

    Returns:
        ``(episodes, stats)``: Minari episode buffers (Dict observations
        ``[T+1, ...]``, actions ``[T, 2]``, relabelled rewards ``[T]``), and a
        :class:`RolloutStats`.
    """
    task = maze_task(name)
    sim = make_pointmaze_env(name, eval=False).unwrapped  # unwrapped: no time limit, we cut ourselves
    compute_reward = make_pointmaze_env(name, eval=True).unwrapped.compute_reward
    controller = WaypointController(sim.maze)
    rng = np.random.default_rng(seed)
    cells = np.asarray(controller.free_cells)
    goal_centre = sim.maze.cell_rowcol_to_xy(np.asarray(task.goal_cell))
    goal_noise = sim.position_noise_range * sim.maze.maze_size_scaling
    probe = task.start_cells is not None
    if probe:
        targets = allowed_targets(controller, task.start_cells, reward_cells(sim.maze, task.goal_cell, goal_noise))
        start_ids = {tuple(c) for c in task.start_cells}

    state = sim.reset(seed=seed)[0]["observation"]
    episodes, n_reached, dropped, dropped_steps, done_steps = [], 0, 0, 0, 0
    with tqdm(total=steps, desc=f"generate {name}", unit="step", disable=not progress, smoothing=0.05) as bar:
        while done_steps < steps:
            options = targets[tuple(controller.cells_of(state[:2])[0])] if probe else cells
            target = sim.maze.cell_rowcol_to_xy(options[rng.integers(len(options))]) + rng.uniform(-target_noise, target_noise, 2)
            eval_goal = goal_centre + rng.uniform(-goal_noise, goal_noise, 2)
            states, actions, reached = [state], [], False
            for _ in range(min(task.max_episode_steps, steps - done_steps)):
                action = controller.action(state[:2], state[2:4], target)
                if action_noise:
                    action = np.clip(action + action_noise * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
                state = sim.step(action)[0]["observation"]
                states.append(state)
                actions.append(action)
                if np.linalg.norm(state[:2] - target) <= reach_threshold:
                    reached = True
                    break
            episode = _episode(states, actions, eval_goal, target, compute_reward)
            if probe and episode["rewards"].any() and start_ids.intersection(
                    map(tuple, controller.cells_of(np.asarray(states)[:, :2]))):
                dropped, dropped_steps = dropped + 1, dropped_steps + len(actions)
                continue
            episodes.append(episode)
            n_reached += reached
            done_steps += len(actions)
            bar.update(len(actions))
    return episodes, RolloutStats(n_reached, dropped, dropped_steps)


def _stitch_report(episodes: list[dict], name: str, stats: RolloutStats) -> dict:
    """The metadata's ``stitch`` entry of a probe: its regions, the two kinds of trajectories, the pieces needed."""
    task = maze_task(name)
    sim = make_pointmaze_env(name, eval=True).unwrapped
    controller = WaypointController(sim.maze)
    goal_cells = reward_cells(sim.maze, task.goal_cell, sim.position_noise_range * sim.maze.maze_size_scaling)
    start = {tuple(c) for c in task.start_cells}
    visits_start = [bool(start.intersection(map(tuple, controller.cells_of(ep["observations"]["observation"][:, :2]))))
                    for ep in episodes]
    returns = np.asarray([float(ep["rewards"].sum()) for ep in episodes])
    from_start = returns[np.asarray(visits_start, dtype=bool)]
    return {
        "start_cells": [list(c) for c in task.start_cells], "goal_region": [list(c) for c in goal_cells],
        "rule": "no goal whose planned cell path contains both a start cell and a goal-region cell",
        "trajectories_visiting_start": int(len(from_start)),
        "their_return_max": float(from_start.max()) if len(from_start) else None,
        "rewarded_trajectories": int((returns > 0).sum()),
        "start_to_goal_trajectories": int((from_start > 0).sum()),
        "pieces_to_goal": stitching_pieces(episodes, controller, task.start_cells),
        "dropped_trajectories": stats.dropped, "dropped_steps": stats.dropped_steps,
    }


def generate(name: str, *, steps: int | None = None, root=None, seed: int = 0, force: bool = False,
             action_noise: float = ACTION_NOISE, target_noise: float = TARGET_NOISE,
             reach_threshold: float = REACH_THRESHOLD, ref_episodes: int | None = None,
             progress: bool = True):
    """Generate (or reuse) the Minari dataset of a maze.

    Args:
        name: ``"maze2d-umaze"``, ``"maze2d-medium"``, ``"maze2d-large"``, or a
            stitching probe, ``"maze2d-umaze-stitch"`` / ``"maze2d-medium-stitch"``.

    Keyword Args:
        steps: transitions to record (default: D4RL's size, :data:`DEFAULT_STEPS`).
        root: Minari root (default ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``).
        seed: seeds the simulator, goals and action noise.
        force: regenerate even if the dataset exists (otherwise it is reused as is).
        action_noise, target_noise, reach_threshold: see the module docstring.
        ref_episodes: episodes per policy for the reference scores (default :data:`REF_EPISODES`).
        progress: show a tqdm progress bar.

    Returns:
        the dataset folder ``ROOT/torchrl_lpt/<name>-v0``.
    """
    ds_id = dataset_id(name)
    steps = DEFAULT_STEPS[name] if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if minari_io.dataset_exists(ds_id, root) and not force:
        stored = minari_io.read_metadata(ds_id, root).get("torchrl_lpt", {})
        asked = {"steps": steps, "seed": seed, "action_noise": action_noise}
        differs = {k: (stored.get(k), v) for k, v in asked.items() if stored.get(k) != v}
        note = f" (stored vs asked: {differs}; pass force=True / --force to regenerate)" if differs else ""
        print(f"reusing {ds_id} at {minari_io.dataset_path(ds_id, root)}{note}")
        return minari_io.dataset_path(ds_id, root)

    ref_episodes = REF_EPISODES if ref_episodes is None else ref_episodes
    start = time.perf_counter()
    episodes, stats = rollout(name, steps, seed=seed, action_noise=action_noise, target_noise=target_noise,
                              reach_threshold=reach_threshold, progress=progress)
    steps_per_s = steps / (time.perf_counter() - start)
    task = maze_task(name)
    ref_min, ref_max = reference_scores(lambda: make_pointmaze_env(name, eval=True), WaypointController.for_env,
                                        episodes=ref_episodes, seed=REF_SEED)
    returns = [float(ep["rewards"].sum()) for ep in episodes]
    data_env, eval_env = make_pointmaze_env(name, eval=False), make_pointmaze_env(name, eval=True)
    settings = {
        "generator": "maze2d", "name": name, "steps": steps, "seed": seed, "action_noise": action_noise,
        "target_noise": target_noise, "reach_threshold": reach_threshold, "goal_cell": list(task.goal_cell),
        "max_episode_steps": task.max_episode_steps,
        "reward": f"sparse: 1 if |achieved_goal - desired_goal| <= {REWARD_RADIUS}",
        "observation_keys": ["/".join(k) for k in observation_keys(data_env.observation_space)],
        "return_scale": LPT_RETURN_SCALES["maze2d"], "ref_episodes": ref_episodes, "ref_seed": REF_SEED,
        "trajectories": len(episodes), "reached_fraction": stats.reached / len(episodes),
        "return_stats": minari_io.describe(returns), "steps_per_second": steps_per_s,
    }
    if task.start_cells is not None:
        settings["stitch"] = _stitch_report(episodes, name, stats)
    metadata = {
        "ref_min_score": ref_min, "ref_max_score": ref_max, "num_episodes_average_score": ref_episodes,
        "algorithm_name": "D4RL maze2d recipe: BFS waypoints + PD controller, random goals"
                          + (", no start-region -> goal trajectory (stitching probe)" if "stitch" in settings else ""),
        "description": (f"{name}: stitching probe (evaluation starts in {list(task.start_cells)}) on"
                        if "stitch" in settings else f"{name} regenerated on")
                       + f" gymnasium-robotics {task.env_id} by torchrl_lpt",
        "torchrl_lpt": settings,
    }
    path = minari_io.write_minari_dataset(
        ds_id, episodes, root=root, observation_space=data_env.observation_space,
        action_space=data_env.action_space, env_spec=data_env.spec, eval_env_spec=eval_env.spec,
        metadata=metadata, force=force,
    )
    r = settings["return_stats"]
    print(f"{ds_id}: {steps:,} steps at {steps_per_s:,.0f} steps/s, {len(episodes):,} trajectories "
          f"({_percent(stats.reached, len(episodes))} reached their goal); return mean {r['mean']:.2f} std {r['std']:.2f} "
          f"max {r['max']:.0f}; ref_min {ref_min:.2f} ref_max {ref_max:.2f}")
    if "stitch" in settings:
        st = settings["stitch"]
        print(f"  stitching probe: {st['start_to_goal_trajectories']} start-region -> goal trajectories, "
              f"{st['trajectories_visiting_start']:,} visit the start region (return max {st['their_return_max']}), "
              f"{st['rewarded_trajectories']:,} earn a reward; the goal takes {st['pieces_to_goal']} pieces; "
              f"{st['dropped_trajectories']} trajectories dropped by the guard")
    return path
