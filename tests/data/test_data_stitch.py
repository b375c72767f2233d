"""Maze2D stitching probes (paper Fig. 2): start-region eval env, the no-direct-trajectory rule, stitchability."""
from __future__ import annotations

import functools
import json
import pickle

import numpy as np
import pytest

from torchrl_lpt.envs.pointmaze import (MAZES, REWARD_RADIUS, STITCH_MAZES, WaypointController, make_pointmaze_env,
                                        make_pointmaze_torchrl_env, maze_task, reward_cells)
from torchrl_lpt.generators import GENERATORS, get_generator, maze2d

PROBES = sorted(STITCH_MAZES)
STEPS = 3000  # measured: enough for both probes to be stitchable (2 pieces) at seed 0


@functools.lru_cache(maxsize=None)
def _probe_data(name: str, seed: int = 0):
    return maze2d.rollout(name, STEPS, seed=seed, progress=False)


def _controller(name: str) -> WaypointController:
    return WaypointController.for_env(make_pointmaze_env(name, eval=True))


def _cells(controller, episode) -> set:
    return set(map(tuple, controller.cells_of(episode["observations"]["observation"][:, :2])))


# ------------------------------------------------------------------ envs
@pytest.mark.parametrize("name", PROBES)
def test_eval_env_starts_in_the_start_region(name):
    task = maze_task(name)
    env = make_pointmaze_env(name, eval=True)
    controller = WaypointController.for_env(env)
    goal = env.unwrapped.maze.cell_rowcol_to_xy(np.asarray(task.goal_cell))
    starts = set()
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        starts.add(tuple(controller.cells_of(obs["achieved_goal"][None])[0]))
        assert np.abs(obs["desired_goal"] - goal).max() <= 0.25 + 1e-9
    assert starts == set(task.start_cells)  # every start cell is used, no other cell
    assert env.spec.max_episode_steps == task.max_episode_steps == MAZES[name.removesuffix("-stitch")].max_episode_steps


def test_torchrl_eval_env_of_a_probe_is_picklable_and_starts_there():
    from torchrl.envs import SerialEnv

    name = "maze2d-umaze-stitch"
    factory = pickle.loads(pickle.dumps(functools.partial(make_pointmaze_torchrl_env, name)))
    env = SerialEnv(3, factory)
    env.set_seed(0)
    xy = env.reset()["observation"][:, :2].numpy()
    env.close()
    controller = _controller(name)
    assert {tuple(c) for c in controller.cells_of(xy)} <= set(maze_task(name).start_cells)


def test_reward_cells_hold_every_rewarded_position():
    for name in PROBES:
        env = make_pointmaze_env(name, eval=True).unwrapped
        maze, task, noise = env.maze, maze_task(name), env.position_noise_range * env.maze.maze_size_scaling
        controller = WaypointController(maze)
        rng = np.random.default_rng(0)
        goals = maze.cell_rowcol_to_xy(np.asarray(task.goal_cell)) + rng.uniform(-noise, noise, (200_000, 2))
        angle, radius = rng.uniform(0, 2 * np.pi, len(goals)), REWARD_RADIUS * np.sqrt(rng.uniform(size=len(goals)))
        xy = goals + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
        rows = np.floor((maze.y_map_center - xy[:, 1]) / maze.maze_size_scaling).astype(int)
        cols = np.floor((xy[:, 0] + maze.x_map_center) / maze.maze_size_scaling).astype(int)
        free = np.asarray(maze.maze_map)[rows, cols] != 1
        hit = set(map(tuple, controller.cells_of(xy[free])))
        assert hit == set(reward_cells(maze, task.goal_cell, noise))
    assert reward_cells(make_pointmaze_env("maze2d-umaze").unwrapped.maze, (1, 1), 0.25) == [(1, 1), (1, 2)]


def test_cells_of_matches_the_maze_lookup():
    controller = _controller("maze2d-medium")
    maze = controller.maze
    xy = np.random.default_rng(1).uniform(-4, 4, (500, 2))
    cells = controller.cells_of(xy)
    for point, cell in zip(xy, cells):
        rowcol = tuple(maze.cell_xy_to_rowcol(point))
        if rowcol in set(controller.free_cells):
            assert tuple(cell) == rowcol
        else:  # outside the maze or in a wall: the nearest free cell
            assert tuple(cell) in set(controller.free_cells)


@pytest.mark.parametrize("name", PROBES)
def test_cell_path_is_the_path_the_controller_drives(name):
    task = maze_task(name)
    env = make_pointmaze_env(name, eval=True)
    controller = WaypointController.for_env(env)
    obs, _ = env.reset(seed=0)
    driven = [tuple(controller.cells_of(obs["achieved_goal"][None])[0])]
    path = controller.cell_path(driven[0], task.goal_cell)
    assert path[0] in task.start_cells and path[-1] == tuple(task.goal_cell)
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in zip(path, path[1:]))
    for _ in range(task.max_episode_steps):
        obs, *_ = env.step(controller(obs))
        cell = tuple(controller.cells_of(obs["achieved_goal"][None])[0])
        if cell != driven[-1]:
            driven.append(cell)
    assert driven == path  # noise-free: the point passes exactly the planned cells, then stays at the goal


# ------------------------------------------------------------------ the probe's data
@pytest.mark.parametrize("name", PROBES)
def test_no_trajectory_goes_from_the_start_region_to_the_goal(name):
    episodes, stats = _probe_data(name)
    controller, start = _controller(name), set(maze_task(name).start_cells)
    assert sum(len(ep["actions"]) for ep in episodes) == STEPS
    first_cells = [tuple(controller.cells_of(ep["observations"]["observation"][:1, :2])[0]) for ep in episodes]
    from_start = [ep for ep, cell in zip(episodes, first_cells) if cell in start]
    assert from_start and all(ep["rewards"].sum() == 0 for ep in from_start)
    # stronger: no trajectory both visits a start cell and earns a reward
    assert not any(start & _cells(controller, ep) and ep["rewards"].any() for ep in episodes)
    assert max(ep["rewards"].sum() for ep in episodes) >= 20  # "middle -> goal" trajectories carry high returns
    assert stats.dropped == 0  # here the rule alone keeps them out (at 1M steps the guard drops 2 of ~14,900)


@pytest.mark.parametrize("name", PROBES)
def test_the_union_of_trajectories_can_be_stitched_to_the_goal(name):
    episodes, _ = _probe_data(name)
    controller, start = _controller(name), set(maze_task(name).start_cells)
    # cells that a trajectory reaches after visiting the start region ...
    after_start = set()
    for ep in episodes:
        cells = [tuple(c) for c in controller.cells_of(ep["observations"]["observation"][:, :2])]
        entry = next((t for t, c in enumerate(cells) if c in start), None)
        if entry is not None:
            after_start.update(cells[entry:])
    # ... from which another trajectory goes on to earn a reward
    def continues_to_goal(ep):
        cells = [tuple(c) for c in controller.cells_of(ep["observations"]["observation"][:, :2])]
        entry = next((t for t, c in enumerate(cells) if c in after_start), None)
        return entry is not None and ep["rewards"][entry:].any()

    assert any(continues_to_goal(ep) for ep in episodes)
    assert maze2d.stitching_pieces(episodes, controller, maze_task(name).start_cells) == 2


def test_the_plain_maze_has_direct_trajectories_that_the_probe_removes():
    # the counterpart: the D4RL recipe on the same maze has a start-region -> goal trajectory
    episodes, _ = maze2d.rollout("maze2d-umaze", 4000, seed=0, progress=False)
    assert maze2d.stitching_pieces(episodes, _controller("maze2d-umaze"), [(3, 1)]) == 1


def test_allowed_targets_exclude_exactly_the_start_to_goal_pairs():
    name = "maze2d-umaze-stitch"
    controller = _controller(name)
    targets = maze2d.allowed_targets(controller, [(3, 1)], [(1, 1), (1, 2)])
    as_sets = {cell: set(map(tuple, t)) for cell, t in targets.items()}
    everything = set(controller.free_cells)
    assert as_sets[(3, 1)] == everything - {(1, 1), (1, 2)}
    assert as_sets[(1, 1)] == as_sets[(1, 2)] == everything - {(3, 1)}
    assert as_sets[(2, 3)] == everything  # from the middle, both ends are allowed


def test_the_guard_drops_trajectories_that_break_the_rule(monkeypatch):
    # Without the rule (every target allowed), start -> goal trajectories happen; the guard must discard them.
    def everything(controller, start_cells, goal_cells):
        cells = np.asarray(controller.free_cells)
        return {cell: cells for cell in controller.free_cells}

    monkeypatch.setattr(maze2d, "allowed_targets", everything)
    name = "maze2d-umaze-stitch"
    episodes, stats = maze2d.rollout(name, 3000, seed=0, progress=False)
    controller, start = _controller(name), set(maze_task(name).start_cells)
    assert stats.dropped > 0 and stats.dropped_steps > 0
    assert sum(len(ep["actions"]) for ep in episodes) == 3000
    assert not any(start & _cells(controller, ep) and ep["rewards"].any() for ep in episodes)


def _episode_through(controller, cells, rewarded_at=()):
    """A hand-made episode visiting the centres of ``cells``; reward 1 on the steps in ``rewarded_at``."""
    xy = np.stack([controller.maze.cell_rowcol_to_xy(np.asarray(c)) for c in cells])
    rewards = np.zeros(len(cells) - 1)
    rewards[list(rewarded_at)] = 1.0
    return {"observations": {"observation": np.concatenate([xy, np.zeros_like(xy)], -1)}, "rewards": rewards}


def test_stitching_pieces_counts_chained_trajectories():
    c = _controller("maze2d-umaze")
    start = [(3, 1)]
    direct = _episode_through(c, [(3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)], rewarded_at=[5])
    first = _episode_through(c, [(3, 1), (3, 2), (3, 3)])
    second = _episode_through(c, [(3, 3), (2, 3), (1, 3), (1, 2), (1, 1)], rewarded_at=[3])
    third_a = _episode_through(c, [(3, 1), (3, 2)])
    third_b = _episode_through(c, [(3, 2), (3, 3), (2, 3)])
    third_c = _episode_through(c, [(2, 3), (1, 3), (1, 2), (1, 1)], rewarded_at=[2])
    backwards = _episode_through(c, [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3)], rewarded_at=[0])  # reward before (3, 3)
    assert maze2d.stitching_pieces([direct], c, start) == 1
    assert maze2d.stitching_pieces([second, first], c, start) == 2
    assert maze2d.stitching_pieces([third_c, third_b, third_a], c, start) == 3
    assert maze2d.stitching_pieces([first, backwards], c, start) is None
    assert maze2d.stitching_pieces([second], c, start) is None


def test_probe_generation_is_seeded():
    a, _ = _probe_data("maze2d-umaze-stitch", 0)
    b, _ = maze2d.rollout("maze2d-umaze-stitch", STEPS, seed=0, progress=False)
    c, _ = maze2d.rollout("maze2d-umaze-stitch", 400, seed=1, progress=False)
    assert len(a) == len(b) and all(np.array_equal(x["actions"], y["actions"]) for x, y in zip(a, b))
    assert all(np.array_equal(x["observations"]["desired_goal"], y["observations"]["desired_goal"]) for x, y in zip(a, b))
    assert not np.array_equal(a[0]["actions"][:50], c[0]["actions"][:50])


# ------------------------------------------------------------------ dataset, CLI, example
def test_generate_writes_metadata_and_references(tmp_path, capsys):
    name = "maze2d-umaze-stitch"
    path = maze2d.generate(name, steps=1500, root=tmp_path, seed=0, ref_episodes=2, progress=False)
    assert path == tmp_path / "torchrl_lpt" / "maze2d-umaze-stitch-v0"
    meta = json.loads((path / "data" / "metadata.json").read_text())
    ours = meta["torchrl_lpt"]
    assert ours["generator"] == "maze2d" and ours["name"] == name and ours["steps"] == 1500
    assert ours["stitch"]["start_to_goal_trajectories"] == 0 and ours["stitch"]["start_cells"] == [[3, 1]]
    assert ours["stitch"]["goal_region"] == [[1, 1], [1, 2]]
    # the random policy never gets from the far tip to the goal in 300 steps, the controller does
    assert meta["ref_min_score"] == 0.0 and meta["ref_max_score"] > 150
    assert "stitching probe" in meta["description"]
    assert "0 start-region -> goal trajectories" in capsys.readouterr().out


def test_reference_max_is_the_controller_from_the_start_region():
    from torchrl_lpt.generators import average_return

    env = make_pointmaze_env("maze2d-umaze-stitch", eval=True)
    from_start = average_return(env, WaypointController.for_env(env), episodes=3, seed=0)
    env = make_pointmaze_env("maze2d-umaze", eval=True)
    anywhere = average_return(env, WaypointController.for_env(env), episodes=10, seed=0)
    assert from_start < anywhere  # the far tip is the longest way to the goal


def test_cli_lists_and_generates_a_probe(tmp_path, monkeypatch, capsys):
    from torchrl_lpt.data.__main__ import main

    assert {"maze2d-umaze-stitch", "maze2d-medium-stitch"} <= set(GENERATORS)
    assert get_generator("maze2d-medium-stitch") is maze2d
    assert maze2d.DEFAULT_STEPS["maze2d-umaze-stitch"] == 1_000_000
    with pytest.raises(SystemExit):
        main(["generate", "--help"])
    assert "maze2d-umaze-stitch" in capsys.readouterr().out
    monkeypatch.setattr(maze2d, "REF_EPISODES", 1)
    assert main(["generate", "maze2d-medium-stitch", "--steps", "700", "--root", str(tmp_path)]) == 0
    assert main(["list", "--root", str(tmp_path)]) == 0
    assert "torchrl_lpt/maze2d-medium-stitch-v0" in capsys.readouterr().out


def test_example_env_factory_and_preset_pick_the_probe(tmp_path):
    from _examples import load_example

    from torchrl_lpt.presets import preset_for
    from torchrl_lpt.data import TrajectoryDataset

    maze2d.generate("maze2d-umaze-stitch", steps=600, root=tmp_path, ref_episodes=1, progress=False)
    ds_id = maze2d.dataset_id("maze2d-umaze-stitch")
    dataset = TrajectoryDataset.from_minari(ds_id, root=tmp_path)
    make_env, maze_name = load_example("lpt_d4rl").env_factory(dataset, ds_id, tmp_path)
    assert maze_name == "maze2d-umaze-stitch"
    env = make_env()
    env.set_seed(3)
    xy = env.reset()["observation"][:2].numpy()
    assert tuple(_controller(maze_name).cells_of(xy[None])[0]) == (3, 1)
    assert preset_for(ds_id).name == "maze2d-umaze"
    assert preset_for("torchrl_lpt/maze2d-medium-stitch-v0").name == "maze2d-medium"


def test_unknown_maze_names_the_probes():
    with pytest.raises(KeyError, match="maze2d-umaze-stitch"):
        maze2d.dataset_id("maze2d-umaze-stich")


# ------------------------------------------------------------------ reporting (issue #11 item 5)
def test_percent_reads_100_or_0_only_when_exact():
    assert maze2d._percent(9987, 10000) == "99.9%"
    assert maze2d._percent(9999, 10000) == "99.9%"
    assert maze2d._percent(1, 10000) == "0.1%"
    assert maze2d._percent(10000, 10000) == "100%" and maze2d._percent(0, 10000) == "0%"
    assert maze2d._percent(1, 3) == "33.3%"


def test_fig2_plot_draws_a_probe(tmp_path):
    pytest.importorskip("matplotlib")
    from torchrl_lpt import plots

    xy = np.array([[-1.0, -1.0], [0.0, -1.0], [1.0, 0.0]])
    assert plots.maze_trajectories("maze2d-umaze-stitch", [xy], [xy], tmp_path / "fig2.png").exists()
