"""The Connect Four dataset (``connect-four``), ESPER's recipe (Paster et al., 2022, Sec. 5).

Each game is played against the stochastic ESPER opponent of
:class:`~torchrl_lpt.envs.connect_four.ConnectFourEnv` by one of two behaviour
policies, drawn 50/50 per game:

* ``specialised`` (label 0): column 6 for its first 5 moves, then column 6 with
  probability 0.1, otherwise a uniformly random column among 0..5 -- it wins only
  when the opponent, whose best reply is then to block column 6, deviates by luck;
* ``optimal`` (label 1): the solver's first best column, epsilon-greedy (0.01).

The default size (:data:`DEFAULT_STEPS`) is ESPER's 1M agent steps; see
docs/connect_four.md for the measured time. Only whole games are kept, so a
dataset holds at least ``steps`` transitions (at most about one game per board more).

Episode buffers: ``observations`` float32 ``[T+1, 84]`` (the env's layout),
``actions`` int64 ``[T]`` (the column actually played), ``rewards`` ``[T]`` (0 until
the last step: +1 win, 0 draw, -1 loss), ``terminations`` ``[T]`` (True at the end),
``truncations`` ``[T]`` (never), and ``infos``: ``action_mask`` bool ``[T+1, 7]`` (all
False after the end), ``behaviour`` int64 ``[T+1]`` (the policy's label, constant)
and ``opponent_column`` int64 ``[T+1]`` (the reply after each step; -1 at t = 0 and
when the game ended on the agent's move). The metadata, under ``"torchrl_lpt"``,
holds every setting, the label names, and the outcome statistics per behaviour.

Games are split over ``workers`` processes (each with its own solver, all sharing the
on-disk cache); the data depend on ``seed`` and ``workers``, not on the cache.
"""
from __future__ import annotations

import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ..envs.connect_four import OBS_DIM, ConnectFourGame, ESPEROpponent, encode_observation
from ..envs.connect_four.policies import OptimalPolicy, SpecialisedPolicy
from ..envs.connect_four.solver import (
    DEFAULT_EXACT_FROM_PLY,
    DEFAULT_HEURISTIC_DEPTH,
    WIDTH,
    ConnectFourSolver,
)
from ..data import minari_io
from ..data.readers import load_minari_dataset

__all__ = ["DEFAULT_STEPS", "BEHAVIOURS", "dataset_id", "generate", "rollout", "outcome_stats", "behaviour_labels"]

DEFAULT_STEPS = {"connect-four": 1_000_000}  # ESPER's size
DATASET_VERSION = 0
BEHAVIOURS = ("specialised", "optimal")  # index = the label stored in infos["behaviour"]
EPSILON = 0.01  # ESPER's epsilon of the optimal player
OPTIMAL_FRACTION = 0.5  # share of games played by the optimal player
N_BOARDS = 256  # boards stepped together per worker


def dataset_id(name: str = "connect-four") -> str:
    """The Minari id, ``torchrl_lpt/connect-four-v0``."""
    if name not in DEFAULT_STEPS:
        raise KeyError(f"unknown Connect Four dataset {name!r}; expected one of {sorted(DEFAULT_STEPS)}")
    return f"torchrl_lpt/{name}-v{DATASET_VERSION}"


def _episode(obs: list, masks: list, actions: list, replies: list, reward: float, label: int) -> dict:
    """One Minari episode buffer from ``T + 1`` observations / masks and ``T`` actions / replies."""
    n = len(actions)
    rewards = np.zeros(n, dtype=np.float32)
    rewards[-1] = reward
    terminations = np.zeros(n, dtype=bool)
    terminations[-1] = True
    return {
        "observations": np.stack(obs).astype(np.float32),
        "actions": np.asarray(actions, dtype=np.int64),
        "rewards": rewards,
        "terminations": terminations,
        "truncations": np.zeros(n, dtype=bool),
        "infos": {
            "action_mask": np.stack(masks),
            "behaviour": np.full(n + 1, label, dtype=np.int64),
            "opponent_column": np.asarray([-1] + replies, dtype=np.int64),
        },
    }


def rollout(steps: int, *, seed: int = 0, epsilon: float = EPSILON, optimal_fraction: float = OPTIMAL_FRACTION,
            n_boards: int = N_BOARDS, solver: ConnectFourSolver | None = None, progress: bool = False) -> list[dict]:
    """Play whole games until at least ``steps`` agent transitions are recorded (one process).

    Args:
        steps: transitions to record (whole games: the last batch may add a few more).

    Keyword Args:
        seed: seeds the opponent, both policies and the per-game policy draw.
        epsilon: the optimal player's epsilon.
        optimal_fraction: probability that a game is played by the optimal player.
        n_boards: games played side by side.
        solver: solver of the opponent and the optimal player (default: a fresh one
            on the default cache).
        progress: show a tqdm bar.

    Returns:
        the episode buffers described in the module docstring, in order of completion.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    solver = solver if solver is not None else ConnectFourSolver()
    n_boards = max(1, min(n_boards, steps // 50))  # small datasets: fewer boards, little overshoot
    seeds = np.random.SeedSequence(seed).spawn(4)
    game = ConnectFourGame(n_boards, ESPEROpponent(solver, seed=seeds[0]))
    policies = (SpecialisedPolicy(seed=seeds[1]), OptimalPolicy(solver, epsilon=epsilon, seed=seeds[2]))
    draw = np.random.default_rng(seeds[3])
    labels = (draw.random(n_boards) < optimal_fraction).astype(np.int64)
    obs = [[o] for o in encode_observation(game.agent, game.mask)]
    masks = [[m] for m in game.legal()]
    actions = [[] for _ in range(n_boards)]
    replies = [[] for _ in range(n_boards)]
    playing = np.ones(n_boards, dtype=bool)
    episodes, recorded = [], 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, unit="step", desc="connect-four")
    # Every game that starts is played to its end and kept; no new game starts once the
    # finished and running games add up to ``steps``, so labels stay 50/50 (stopping on a
    # count of finished steps alone would favour the short, specialised games).
    while playing.any():
        cols = np.zeros(n_boards, dtype=np.int64)
        for label, policy in enumerate(policies):
            idx = np.flatnonzero(playing & (labels == label))
            if len(idx):
                cols[idx] = policy.act(game.agent[idx], game.mask[idx])
        res = game.step(cols, which=playing)
        next_obs, next_masks = encode_observation(game.agent, game.mask), game.legal()
        for i in np.flatnonzero(playing):
            actions[i].append(int(res["played_column"][i]))
            replies[i].append(int(res["opponent_column"][i]))
            obs[i].append(next_obs[i])
            masks[i].append(next_masks[i])
        done = np.flatnonzero(res["done"])
        for i in done:
            episodes.append(_episode(obs[i], masks[i], actions[i], replies[i], float(res["reward"][i]), labels[i]))
            recorded += len(actions[i])
            if bar is not None:
                bar.update(len(actions[i]))
        if len(done):
            game.reset(res["done"])
            labels[done] = draw.random(len(done)) < optimal_fraction
            fresh_obs, fresh_masks = encode_observation(game.agent[done], game.mask[done]), game.legal()[done]
            for j, i in enumerate(done):
                obs[i], masks[i], actions[i], replies[i] = [fresh_obs[j]], [fresh_masks[j]], [], []
            running = sum(len(actions[i]) for i in np.flatnonzero(playing))
            for i in done:  # the freshly reset boards start a game only while more steps are due
                if recorded + running >= steps:
                    playing[i] = False
                else:
                    running += 1  # reserve: a started game records at least one step
    if bar is not None:
        bar.close()
    solver.save()
    return episodes


def _worker(args: tuple) -> tuple[list[dict], dict]:
    steps, seed, kwargs = args
    solver = ConnectFourSolver(exact_from_ply=kwargs.pop("exact_from_ply"),
                               heuristic_depth=kwargs.pop("heuristic_depth"))
    episodes = rollout(steps, seed=seed, solver=solver, **kwargs)
    return episodes, {"solved": solver.solved, "search_seconds": solver.search_seconds, "nodes": solver.nodes}


def outcome_stats(episodes: list[dict]) -> dict:
    """Per behaviour (and ``"all"``): games, steps, win / draw / loss rates, mean return and length."""
    def stats(eps):
        returns = np.array([float(ep["rewards"].sum()) for ep in eps])
        lengths = np.array([len(ep["rewards"]) for ep in eps])
        if not len(eps):
            return {"games": 0, "steps": 0}
        return {"games": len(eps), "steps": int(lengths.sum()), "win": float(np.mean(returns == 1)),
                "draw": float(np.mean(returns == 0)), "loss": float(np.mean(returns == -1)),
                "return_mean": float(returns.mean()), "length_mean": float(lengths.mean())}

    out = {name: stats([ep for ep in episodes if ep["infos"]["behaviour"][0] == label])
           for label, name in enumerate(BEHAVIOURS)}
    out["all"] = stats(episodes)
    return out


def behaviour_labels(dataset_id_: str = "torchrl_lpt/connect-four-v0", root=None) -> np.ndarray:
    """int64 [n_episodes]: the behaviour label of every stored episode (index into :data:`BEHAVIOURS`)."""
    dataset = load_minari_dataset(dataset_id_, root)
    return np.array([int(ep.infos["behaviour"][0]) for ep in dataset.iterate_episodes()], dtype=np.int64)


def _spaces():
    from gymnasium import spaces

    return spaces.Box(0.0, 1.0, shape=(OBS_DIM,), dtype=np.float32), spaces.Discrete(WIDTH)


def generate(name: str = "connect-four", *, steps: int | None = None, root=None, seed: int = 0, force: bool = False,
             epsilon: float = EPSILON, optimal_fraction: float = OPTIMAL_FRACTION, workers: int = 2,
             n_boards: int = N_BOARDS, exact_from_ply: int = DEFAULT_EXACT_FROM_PLY,
             heuristic_depth: int = DEFAULT_HEURISTIC_DEPTH, progress: bool = True):
    """Generate (or reuse) the Connect Four Minari dataset.

    Args:
        name: ``"connect-four"``.

    Keyword Args:
        steps: agent transitions (default :data:`DEFAULT_STEPS`; ESPER used 1M).
        root: Minari root (default ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``).
        seed: seeds everything random (with ``workers``, fixes the data).
        force: regenerate even if the dataset exists (otherwise it is reused as is).
        epsilon, optimal_fraction: see :func:`rollout`.
        workers: processes (the games are split evenly; 1 runs in this process).
        n_boards: games played side by side per process.
        exact_from_ply, heuristic_depth: the solver's, see
            :class:`~torchrl_lpt.envs.connect_four.solver.ConnectFourSolver`.
        progress: show a progress bar (single process) and print the outcome table.

    Returns:
        the dataset folder ``ROOT/torchrl_lpt/connect-four-v0``.
    """
    ds_id = dataset_id(name)
    steps = DEFAULT_STEPS[name] if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if minari_io.dataset_exists(ds_id, root) and not force:
        stored = minari_io.read_metadata(ds_id, root).get("torchrl_lpt", {})
        asked = {"steps": steps, "seed": seed, "epsilon": epsilon, "workers": workers}
        differs = {k: (stored.get(k), v) for k, v in asked.items() if stored.get(k) != v}
        note = f" (stored vs asked: {differs}; pass force=True / --force to regenerate)" if differs else ""
        print(f"reusing {ds_id} at {minari_io.dataset_path(ds_id, root)}{note}")
        return minari_io.dataset_path(ds_id, root)

    start = time.perf_counter()
    kwargs = {"epsilon": epsilon, "optimal_fraction": optimal_fraction, "n_boards": n_boards,
              "exact_from_ply": exact_from_ply, "heuristic_depth": heuristic_depth}
    shares = [steps // workers + (k < steps % workers) for k in range(workers)]
    jobs = [(share, int(np.random.SeedSequence([seed, k]).generate_state(1)[0]), dict(kwargs))
            for k, share in enumerate(shares) if share > 0]
    if len(jobs) == 1:
        results = [_worker((jobs[0][0], jobs[0][1], {**jobs[0][2], "progress": progress}))]
    else:
        with ProcessPoolExecutor(len(jobs), mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(pool.map(_worker, jobs))
    episodes = [ep for eps, _ in results for ep in eps]
    seconds = time.perf_counter() - start
    n_steps = sum(len(ep["rewards"]) for ep in episodes)
    stats = outcome_stats(episodes)
    solver_stats = {k: sum(r[k] for _, r in results) for k in ("solved", "search_seconds", "nodes")}
    settings = {
        "generator": "connect_four", "name": name, "steps": steps, "recorded_steps": n_steps, "seed": seed,
        "workers": workers, "n_boards": n_boards, "epsilon": epsilon, "optimal_fraction": optimal_fraction,
        "behaviours": list(BEHAVIOURS), "specialised": {"first_moves": 5, "column": 6, "column_prob": 0.1},
        "opponent": {"rule": "ESPER: first best column; if it is 6, a random legal column of 0..5 w.p. 0.2",
                     "deviation_prob": 0.2, "exact_from_ply": exact_from_ply, "heuristic_depth": heuristic_depth},
        "observation": "one-hot [2, 6, 7] (agent, opponent; rows top to bottom) flattened to [84]",
        "illegal_moves": "remapped to the leftmost open column (actions store the column played)",
        "reward": "+1 win, 0 draw, -1 loss, at the last step", "return_scale": 1.0,
        "outcomes": stats, "trajectories": len(episodes), "return_stats": minari_io.describe(
            [float(ep["rewards"].sum()) for ep in episodes]),
        "seconds": seconds, "steps_per_second": n_steps / seconds, "solver": solver_stats,
    }
    metadata = {
        "algorithm_name": "ESPER Connect Four: 50/50 specialised / epsilon-greedy optimal vs stochastic opponent",
        "description": "Connect Four vs ESPER's stochastic solver opponent (Paster et al., 2022), by torchrl_lpt",
        "torchrl_lpt": settings,
    }
    observation_space, action_space = _spaces()
    path = minari_io.write_minari_dataset(ds_id, episodes, root=root, observation_space=observation_space,
                                          action_space=action_space, metadata=metadata, force=force)
    if progress:
        print(f"{ds_id}: {n_steps:,} steps, {len(episodes):,} games in {seconds:.0f}s "
              f"({n_steps / seconds:,.0f} steps/s; {solver_stats['solved']:,} positions solved in "
              f"{solver_stats['search_seconds']:.0f}s of search)")
        print(format_outcomes(stats))
    return path


def format_outcomes(stats: dict) -> str:
    """Table of :func:`outcome_stats`."""
    lines = [f"  {'behaviour':<12}{'games':>9}{'steps':>11}{'win':>7}{'draw':>7}{'loss':>7}{'return':>8}{'length':>8}"]
    for name, s in stats.items():
        if s["games"]:
            lines.append(f"  {name:<12}{s['games']:>9,}{s['steps']:>11,}{s['win']:>7.3f}{s['draw']:>7.3f}"
                         f"{s['loss']:>7.3f}{s['return_mean']:>8.3f}{s['length_mean']:>8.2f}")
    return "\n".join(lines)
