"""AntMaze datasets (``antmaze-umaze``, ``antmaze-umaze-diverse``), D4RL's recipe on gymnasium-robotics.

The recipe (D4RL's AntMaze, as Minari re-made it for ``AntMaze_*-v4``: a goal-reaching Ant policy steered
through the maze by waypoints, Gaussian noise of std 0.2 on its actions, clipped to ``[-1, 1]``, 1M steps):

1. the behaviour policy is the package's goal-reaching Ant (``torchrl_lpt/AntGoal-v0``,
   :mod:`torchrl_lpt.envs.antgoal`) trained with :mod:`.sac` and exported to ``policies/antgoal``; its
   actions are sampled from its ``TanhNormal`` (as Minari's script sampled SB3's), then noised;
2. :class:`WaypointAnt` gives it, as its goal, the next waypoint of D4RL's maze2d expert
   (:class:`~torchrl_lpt.envs.pointmaze.WaypointController`: the next cell's centre on a shortest cell
   path, the goal itself in the goal's cell);
3. ``antmaze-umaze``: the ant starts at one tip of the U (the maze's reset cell, plus the env's in-cell
   noise) and is sent to the goal at the other tip; ``antmaze-umaze-diverse``: each trajectory starts in a
   random cell and is sent to a random goal (the env's own draws);
4. rewards are the evaluation task's, against the *evaluation* goal (the goal cell plus the env's in-cell
   noise, drawn per trajectory and stored as ``desired_goal``): 1 at the first step within 0.45 of it,
   where the trajectory ends (terminated), else 0; so every return is 0 or 1, the paper's "reward of 1 if
   hitting the target location and 0 otherwise" (Sec. 4.1). A trajectory also ends (truncated) at the
   task's 700 steps and, in ``-diverse``, when the ant reaches the goal it was sent to; the env is then reset.

Where this departs from D4RL: D4RL did not reset at the goal, so its data split there into many one-step
trajectories (the paper's appendix, "Discussion on data quality of Antmaze medium and large"); here each
trajectory is one attempt from a reset. The evaluation env (``eval_env_spec``) is ``AntMaze_UMaze-v5`` on
the same map with ``continuing_task=False`` (the episode ends at the goal, return 0 or 1), 700 steps, and
the 27 ant observations without contact forces, as the data.

The dataset id is ``torchrl_lpt/<name>-v0``; reference scores are D4RL's AntMaze ones (0 and 1, so the
normalised score is 100 x the success rate); the metadata's ``"torchrl_lpt"`` entry holds every setting,
the behaviour snapshot, the success fraction and the throughput.
"""
from __future__ import annotations

import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from ..data import minari_io
from ..data.references import D4RL_REF_SCORES
from ..envs.antgoal import ENV_ID as POLICY_ENV_ID
from ..envs.antgoal import SUCCESS_RADIUS  # gymnasium-robotics' MazeEnv success distance
from ..envs.pointmaze import WaypointController
from .locomotion import load_policy_index
from .sac import load_snapshot

__all__ = ["DEFAULT_STEPS", "NAMES", "WaypointAnt", "dataset_id", "generate", "make_antmaze_env", "rollout"]

NAMES = ("antmaze-umaze", "antmaze-umaze-diverse")
DEFAULT_STEPS = {name: 1_000_000 for name in NAMES}  # D4RL's size
DATASET_VERSION = 0
ACTION_NOISE = 0.2  # std of the Gaussian added to the policy's action (Minari's AntMaze script)
MAX_EPISODE_STEPS = 700  # the umaze task's horizon (AntMaze_UMaze's time limit, the antmaze preset's)
N_ENVS = 10  # envs stepped together (the data depend on it, with the seed)
POLICY = "antgoal"  # POLICY_ROOT/antgoal, the export of the AntGoal-v0 SAC run
MAZE_ENV_ID = "AntMaze_UMaze-v5"


def _maps():
    from gymnasium_robotics.envs.maze import maps

    umaze = [list(row) for row in maps.U_MAZE]
    umaze[1][1], umaze[3][1] = maps.GOAL, maps.RESET  # start at one tip of the U, goal at the other
    return {"antmaze-umaze": umaze, "antmaze-umaze-diverse": [list(row) for row in maps.U_MAZE], "eval": umaze}


def dataset_id(name: str) -> str:
    """The Minari id of a dataset, ``torchrl_lpt/<name>-v0``."""
    if name not in NAMES:
        raise KeyError(f"unknown AntMaze dataset {name!r}; expected one of {NAMES}")
    return f"torchrl_lpt/{name}-v{DATASET_VERSION}"


def make_antmaze_env(name: str = "eval", *, max_episode_steps: int = MAX_EPISODE_STEPS) -> gym.Env:
    """The gymnasium-robotics env of a dataset's data (``name``) or of its evaluation (``"eval"``).

    Data envs are continuing (this module ends trajectories itself); the evaluation env ends the episode at
    the goal. All observe the ant without contact forces (27 values, D4RL's qpos/qvel less x, y).
    """
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    maps = _maps()
    if name not in maps:
        raise KeyError(f"unknown AntMaze env {name!r}; expected one of {sorted(maps)}")
    return gym.make(MAZE_ENV_ID, maze_map=maps[name], continuing_task=name != "eval", reset_target=False,
                    include_cfrc_ext_in_observation=False, max_episode_steps=max_episode_steps)


class WaypointAnt:
    """The goal-reaching Ant policy steered through a maze by waypoints.

    The policy sees ``[ant observation (27), waypoint - (x, y)]`` (``torchrl_lpt/AntGoal-v0``'s layout) where
    the waypoint is :class:`~torchrl_lpt.envs.pointmaze.WaypointController`'s on the way to ``goal``.

    Args:
        maze: the gymnasium-robotics ``Maze`` (``env.unwrapped.maze``).
        actor: a TorchRL actor reading ``"observation"`` ``[N, 29]`` and writing ``"action"``
            (:func:`~torchrl_lpt.generators.sac.load_snapshot`).

    Keyword Args:
        action_noise: std of the Gaussian added to its actions before the clip to ``[-1, 1]``.
        rng: numpy ``Generator`` of that noise.
    """

    def __init__(self, maze, actor, *, action_noise: float = 0.0, rng: np.random.Generator | None = None):
        if action_noise < 0:
            raise ValueError(f"action_noise must be >= 0, got {action_noise}")
        self.controller = WaypointController(maze)
        self.actor, self.action_noise = actor, action_noise
        self.rng = rng if rng is not None else np.random.default_rng()

    def policy_input(self, observation: np.ndarray, xy: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``[29]`` float32: the ant's observation, then the next waypoint minus its position."""
        return np.concatenate([observation, self.controller.waypoint(xy, goal) - xy]).astype(np.float32)

    def __call__(self, maze_obs: list[dict], goals: list[np.ndarray]) -> np.ndarray:
        """Actions ``[N, 8]`` float32 for N envs' Dict observations, each steered to its goal."""
        from tensordict import TensorDict

        x = np.stack([self.policy_input(o["observation"], o["achieved_goal"], g) for o, g in zip(maze_obs, goals)])
        with torch.no_grad():
            action = self.actor(TensorDict({"observation": torch.from_numpy(x)}, [len(x)]))["action"].numpy()
        if self.action_noise:
            action = action + self.action_noise * self.rng.standard_normal(action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


class _Stream:
    """One env's trajectories: steps, the evaluation reward, where a trajectory ends, the buffers."""

    def __init__(self, name: str, env: gym.Env, eval_goal_cell: np.ndarray, seed: int, rng: np.random.Generator):
        self.name, self.env, self.rng = name, env, rng
        self.cell_xy = eval_goal_cell
        self.noise = env.unwrapped.position_noise_range * env.unwrapped.maze.maze_size_scaling
        self.obs, _ = env.reset(seed=seed)
        self._start()

    def _start(self) -> None:
        if self.name == "antmaze-umaze":  # sent to the evaluation goal itself (the env drew its noise)
            self.eval_goal = self.obs["desired_goal"].copy()
        else:  # sent to the env's random goal; rewarded against a fresh draw of the evaluation goal
            self.eval_goal = self.cell_xy + self.rng.uniform(-self.noise, self.noise, 2)
        self.goal = self.obs["desired_goal"].copy()
        self.buffer = {"observations": [self._stored(self.obs)], "actions": [], "rewards": [], "terminations": [],
                       "truncations": []}

    def _stored(self, obs: dict) -> dict:
        return {"observation": obs["observation"], "achieved_goal": obs["achieved_goal"],
                "desired_goal": self.eval_goal.copy()}

    def step(self, action: np.ndarray) -> dict | None:
        """Step the env; the finished trajectory's buffer when one ended (the env is then reset), else None."""
        obs, _, _, truncated, _ = self.env.step(action)
        xy = obs["achieved_goal"]
        success = bool(np.linalg.norm(xy - self.eval_goal) <= SUCCESS_RADIUS)
        sent_there = self.name != "antmaze-umaze" and bool(np.linalg.norm(xy - self.goal) <= SUCCESS_RADIUS)
        end = success or truncated or sent_there
        for key, value in zip(("observations", "actions", "rewards", "terminations", "truncations"),
                              (self._stored(obs), action, float(success), success, end and not success)):
            self.buffer[key].append(value)
        self.obs = obs
        if not end:
            return None
        done = self.close()
        self.obs, _ = self.env.reset()
        self._start()
        return done

    def close(self) -> dict | None:
        """The trajectory under way as a Minari episode buffer (None if it has no step), cut there."""
        b = self.buffer
        if not b["actions"]:
            return None
        b["truncations"][-1] = not b["terminations"][-1]
        return {"observations": {k: np.stack([o[k] for o in b["observations"]]).astype(np.float64)
                                 for k in b["observations"][0]},
                "actions": np.stack(b["actions"]).astype(np.float32), "rewards": np.asarray(b["rewards"]),
                "terminations": np.asarray(b["terminations"]), "truncations": np.asarray(b["truncations"])}


def rollout(name: str, steps: int, actor, *, seed: int = 0, action_noise: float = ACTION_NOISE,
            n_envs: int = N_ENVS, progress: bool = True) -> list[dict]:
    """``steps`` transitions of ``name``'s recipe from ``n_envs`` envs in lock step (one policy call a step).

    Returns:
        Minari episode buffers in the order the trajectories ended; those under way at ``steps`` are cut.
    """
    dataset_id(name)
    ss = np.random.SeedSequence(seed)
    env_seeds, goal_seed, noise_seed = ss.generate_state(n_envs), *ss.spawn(2)
    goal_rng, envs = np.random.default_rng(goal_seed), [make_antmaze_env(name) for _ in range(n_envs)]
    maze = envs[0].unwrapped.maze
    goal_cell = next(maze.cell_rowcol_to_xy(np.array([i, j])) for i, row in enumerate(_maps()["eval"])
                     for j, c in enumerate(row) if c == "g")
    driver = WaypointAnt(maze, actor, action_noise=action_noise, rng=np.random.default_rng(noise_seed))
    streams = [_Stream(name, env, goal_cell, int(s), goal_rng) for env, s in zip(envs, env_seeds)]
    episodes, t = [], 0
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.random.fork_rng(), set_exploration_type(ExplorationType.RANDOM), \
            tqdm(total=steps, desc=f"generate {name}", unit="step", disable=not progress, smoothing=0.05) as bar:
        torch.manual_seed(seed)
        while t < steps:
            active = streams[: min(n_envs, steps - t)]
            actions = driver([s.obs for s in active], [s.goal for s in active])
            episodes += [ep for s, a in zip(active, actions) if (ep := s.step(a)) is not None]
            t += len(active)
            bar.update(len(active))
    episodes += [ep for s in streams if (ep := s.close()) is not None]
    for env in envs:
        env.close()
    return episodes


def generate(name: str, *, steps: int | None = None, root=None, seed: int = 0, force: bool = False,
             policy_dir=None, action_noise: float = ACTION_NOISE, n_envs: int = N_ENVS, progress: bool = True):
    """Generate (or reuse) ``torchrl_lpt/<name>-v0``.

    Args:
        name: ``"antmaze-umaze"`` or ``"antmaze-umaze-diverse"``.

    Keyword Args:
        steps: transitions (default 1M, D4RL's).
        root: Minari root (default ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``).
        seed: seeds the envs, the evaluation goals, the action noise and the policy's sampling.
        force: regenerate even if the dataset exists.
        policy_dir: the goal-reaching Ant's exported series (default the package's ``policies/antgoal``);
            its ``medium`` snapshot (``export --medium``) is the behaviour policy.
        action_noise: std of the Gaussian on the policy's actions.
        n_envs: envs stepped in lock step.
        progress: show a tqdm progress bar.

    Returns:
        the dataset folder ``ROOT/torchrl_lpt/<name>-v0``.
    """
    ds_id = dataset_id(name)
    size = int(steps) if steps is not None else DEFAULT_STEPS[name]
    if size < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    try:
        index, folder = load_policy_index(POLICY, policy_dir, env_id=POLICY_ENV_ID)
    except FileNotFoundError as err:
        raise FileNotFoundError(
            f"{err}\nThe AntGoal run has no medium return: train it with --no-stop-at-medium and export the "
            "snapshot that reaches goals with `export RUN --medium step_NNNNNNN.pt` (docs/data.md, AntMaze)") from None
    if minari_io.dataset_exists(ds_id, root) and not force:
        print(f"reusing {ds_id} at {minari_io.dataset_path(ds_id, root)}")
        return minari_io.dataset_path(ds_id, root)
    actor, snapshot = load_snapshot(Path(folder) / index["medium"])
    start = time.perf_counter()
    episodes = rollout(name, size, actor, seed=seed, action_noise=action_noise, n_envs=n_envs, progress=progress)
    steps_per_s = size / (time.perf_counter() - start)
    returns = [float(ep["rewards"].sum()) for ep in episodes]
    lengths = [len(ep["rewards"]) for ep in episodes]
    ref_min, ref_max = D4RL_REF_SCORES["antmaze"]
    settings = {
        "generator": "antmaze", "name": name, "steps": size, "seed": seed, "n_envs": n_envs,
        "action_noise": action_noise, "max_episode_steps": MAX_EPISODE_STEPS, "policy_dir": str(folder),
        "policy": index["medium"], "policy_env_steps": snapshot["env_steps"],
        "policy_eval_return": index.get("medium_eval_return"), "trajectories": len(episodes),
        "success_fraction": float(np.mean(returns)), "return_stats": minari_io.describe(returns),
        "length_stats": minari_io.describe(lengths), "steps_per_second": steps_per_s,
    }
    data_env, eval_env = make_antmaze_env(name), make_antmaze_env("eval")
    path = minari_io.write_minari_dataset(
        ds_id, episodes, root=root, observation_space=data_env.observation_space,
        action_space=data_env.action_space, env_spec=data_env.spec, eval_env_spec=eval_env.spec,
        metadata={"ref_min_score": ref_min, "ref_max_score": ref_max,
                  "algorithm_name": "SAC goal-reaching Ant (TorchRL) + maze2d waypoints, D4RL's AntMaze recipe",
                  "description": f"{name}: D4RL's AntMaze recipe on gymnasium-robotics {MAZE_ENV_ID}, "
                                 "regenerated by torchrl_lpt (returns 0/1: the evaluation goal reached)",
                  "torchrl_lpt": settings},
        force=force,
    )
    data_env.close()
    eval_env.close()
    print(f"{ds_id}: {size:,} steps at {steps_per_s:,.0f} steps/s, {len(episodes):,} trajectories, "
          f"{100 * settings['success_fraction']:.1f}% reach the goal")
    return path
