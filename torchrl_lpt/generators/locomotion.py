"""Gym-MuJoCo locomotion datasets (``hopper-``, ``walker2d-``, ``halfcheetah-`` ``medium`` / ``medium-replay``).

D4RL's recipe, rebuilt from shipped SAC snapshots (:mod:`.sac` trains and exports them):

* **medium**: rollouts of the *medium* snapshot, the first SAC snapshot whose
  deterministic evaluation return reached 1/3 of D4RL's expert reference, with
  actions *sampled* from its ``TanhNormal`` (as D4RL's behaviour policies acted);
  1M steps by default, as D4RL.
* **medium-replay**: D4RL's is SAC's replay buffer until medium. We do not ship
  that buffer; we re-enact it. Step ``t`` of the dataset is taken by what SAC
  ran at its step ``t``: uniform random actions during its warm-up
  (``init_random_steps``), then the latest shipped snapshot at or before ``t``
  (sampled actions). Episodes run on across a policy switch, as in training.
  The default size is the number of env steps SAC took to reach medium; a
  smaller ``steps`` scales the schedule. This is an approximation: policies
  between two snapshots are replaced by the earlier one, and the data are fresh
  rollouts, not the exact transitions SAC stored.

Both are written in Minari's format with the layout of Minari's
``mujoco/<env>/medium-v0``: ``observations`` float64 ``[T+1, obs_dim]`` (the
env's own ``Box``), ``actions`` float32 ``[T, act_dim]``, env spec and eval env
spec ``<Env>-v5`` with its 1000-step limit. ``terminations`` (the robot fell) and
``truncations`` (time limit, or the dataset's size cut an episode) are kept
apart. ``n_envs`` envs are stepped in lock step so that one batched policy call
serves them all; the result is deterministic given ``seed`` and ``n_envs``.

The dataset id is ``torchrl_lpt/<name>-v0``. Its metadata carries D4RL's
reference scores (``ref_min_score`` / ``ref_max_score``: the published
random / expert returns of the env) and, under ``"torchrl_lpt"``, the schedule
of snapshots, every setting, the return statistics and the throughput.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from ..data import minari_io
from ..data.references import D4RL_REF_SCORES, LPT_RETURN_SCALES
from .sac import POLICY_ROOT, load_snapshot

__all__ = ["ENVS", "KINDS", "DEFAULT_STEPS", "D4RL_SIZES", "dataset_id", "load_policy_index", "schedule",
           "rollout", "generate"]

ENVS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}
KINDS = ("medium", "medium-replay")
# D4RL v2 sizes (transitions). Medium-replay's is however many steps SAC took to reach medium,
# so ours defaults to our own run's (``None`` here: read from the shipped policy index).
D4RL_SIZES = {"hopper-medium": 1_000_000, "hopper-medium-replay": 402_000,
              "walker2d-medium": 1_000_000, "walker2d-medium-replay": 302_000,
              "halfcheetah-medium": 1_000_000, "halfcheetah-medium-replay": 202_000}
DEFAULT_STEPS: dict[str, int | None] = {f"{e}-{k}": (1_000_000 if k == "medium" else None) for e in ENVS for k in KINDS}
DATASET_VERSION = 0
N_ENVS = 10  # envs stepped together (part of what the data depend on, with the seed)


def _parse(name: str) -> tuple[str, str]:
    for env in ENVS:
        for kind in KINDS:
            if name == f"{env}-{kind}":
                return env, kind
    raise KeyError(f"unknown locomotion dataset {name!r}; expected one of {sorted(DEFAULT_STEPS)}")


def dataset_id(name: str) -> str:
    """The Minari id of a dataset, ``torchrl_lpt/<name>-v0``."""
    _parse(name)
    return f"torchrl_lpt/{name}-v{DATASET_VERSION}"


def load_policy_index(env: str, policy_dir=None, *, env_id: str | None = None) -> tuple[dict, Path]:
    """``(index, folder)`` of the snapshot series of ``env`` (``hopper``, ..., ``antgoal``).

    Args:
        policy_dir: folder with ``index.json`` and the snapshots (default: the package's
            ``policies/<env>``, written by ``python -m torchrl_lpt.generators.sac export``).

    Keyword Args:
        env_id: the gymnasium id the series must be for (default: ``ENVS[env]``, the locomotion envs).
    """
    env_id = env_id or ENVS.get(env)
    folder = Path(policy_dir) if policy_dir is not None else POLICY_ROOT / env
    index_file = folder / "index.json"
    if not index_file.is_file():
        raise FileNotFoundError(
            f"no behaviour policies for {env!r} at {folder} (no index.json). Train and ship them with\n"
            f"  python -m torchrl_lpt.generators.sac --env {env_id or env} --out RUN --resume\n"
            f"  python -m torchrl_lpt.generators.sac export RUN\n"
            "or pass policy_dir= a folder written by that export.")
    index = json.loads(index_file.read_text())
    missing = [s["file"] for s in index["snapshots"] if not (folder / s["file"]).is_file()]
    if missing:
        raise FileNotFoundError(f"{index_file} lists snapshots that are not in {folder}: {missing}")
    if env_id is not None and index["env_id"] != env_id:
        raise ValueError(f"{index_file} is for {index['env_id']}, not {env_id}")
    return index, folder


def schedule(index: dict, kind: str, steps: int | None = None) -> list[tuple[int, str | None]]:
    """Which policy takes each step: ``[(first_step, snapshot file or None = uniform random), ...]``.

    ``medium``: the medium snapshot throughout. ``medium-replay``: uniform random until
    ``init_random_steps``, then the latest snapshot at or before each step, up to the step
    medium was reached (``medium_env_steps``, the default size); with ``steps``, every
    boundary is scaled by ``steps / medium_env_steps``.
    """
    if kind == "medium":
        return [(0, index["medium"])]
    if kind != "medium-replay":
        raise KeyError(f"unknown kind {kind!r}; expected one of {KINDS}")
    total, warmup = int(index["medium_env_steps"]), int(index["init_random_steps"])
    segments: list[tuple[int, str | None]] = [(0, None)]
    for snap in sorted(index["snapshots"], key=lambda s: s["env_steps"]):
        if snap["env_steps"] >= total:
            break
        start = max(int(snap["env_steps"]), warmup)
        if segments[-1][0] == start:
            segments[-1] = (start, snap["file"])
        else:
            segments.append((start, snap["file"]))
    segments = [s for s in segments if s[0] < total]
    if steps is not None and steps != total:
        scaled = [(int(round(start * steps / total)), f) for start, f in segments]
        # keep the last policy of every scaled start (a tiny size may merge segments)
        segments = [seg for i, seg in enumerate(scaled) if i + 1 == len(scaled) or scaled[i + 1][0] != seg[0]]
        segments = [s for s in segments if s[0] < steps]
    return segments


def _episode_buffer(obs: list, actions: list, rewards: list, terminated: bool) -> dict:
    n = len(actions)
    terminations = np.zeros(n, dtype=bool)
    truncations = np.zeros(n, dtype=bool)
    (terminations if terminated else truncations)[-1] = True
    return {"observations": np.asarray(obs, dtype=np.float64), "actions": np.asarray(actions, dtype=np.float32),
            "rewards": np.asarray(rewards, dtype=np.float64), "terminations": terminations,
            "truncations": truncations}


def rollout(env_id: str, segments: list[tuple[int, str | None]], steps: int, *, policy_dir, seed: int = 0,
            n_envs: int = N_ENVS, deterministic: bool = False, progress: bool = True) -> list[dict]:
    """Step ``n_envs`` copies of ``env_id`` for ``steps`` transitions in all, policies switched per ``segments``.

    Returns:
        Minari episode buffers, in the order the episodes ended; the episodes still
        under way at ``steps`` are cut there (truncated).
    """
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    envs = [gym.make(env_id) for _ in range(n_envs)]
    space = envs[0].action_space
    env_seeds = np.random.SeedSequence(seed).generate_state(n_envs)
    uniform = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    policies = {f: load_snapshot(Path(policy_dir) / f)[0] for _, f in segments if f is not None}
    starts = [s for s, _ in segments]

    current = [[o] for o in (env.reset(seed=int(s))[0] for env, s in zip(envs, env_seeds))]
    acts, rews = [[] for _ in envs], [[] for _ in envs]
    episodes, t = [], 0
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.random.fork_rng(), set_exploration_type(mode), torch.no_grad(), \
            tqdm(total=steps, desc=f"generate {env_id}", unit="step", disable=not progress, smoothing=0.05) as bar:
        torch.manual_seed(seed)
        while t < steps:
            n = min(n_envs, steps - t)
            policy_file = segments[int(np.searchsorted(starts, t, side="right")) - 1][1]
            obs = np.stack([current[i][-1] for i in range(n)])
            if policy_file is None:
                action = uniform.uniform(space.low, space.high, size=(n, *space.shape)).astype(np.float32)
            else:
                td = TensorDict({"observation": torch.as_tensor(obs, dtype=torch.float32)}, [n])
                action = policies[policy_file](td)["action"].numpy()
            for i in range(n):
                o, r, term, trunc, _ = envs[i].step(action[i])
                current[i].append(o)
                acts[i].append(action[i])
                rews[i].append(float(r))
                if term or trunc:
                    episodes.append(_episode_buffer(current[i], acts[i], rews[i], terminated=bool(term)))
                    current[i], acts[i], rews[i] = [envs[i].reset()[0]], [], []
            t += n
            bar.update(n)
    for i in range(n_envs):  # the size cuts the episodes under way
        if acts[i]:
            episodes.append(_episode_buffer(current[i], acts[i], rews[i], terminated=False))
    return episodes


def generate(name: str, *, steps: int | None = None, root=None, seed: int = 0, force: bool = False,
             policy_dir=None, n_envs: int = N_ENVS, deterministic: bool = False, ref_episodes=None,
             progress: bool = True):
    """Generate (or reuse) ``torchrl_lpt/<name>-v0``.

    Args:
        name: ``"hopper-medium"``, ``"hopper-medium-replay"``, ``"walker2d-medium"``, ... .

    Keyword Args:
        steps: transitions (default: 1M for medium, SAC's steps to medium for medium-replay).
        root: Minari root (default ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``).
        seed: seeds the envs, the uniform warm-up actions and the policies' action sampling.
        force: regenerate even if the dataset exists (otherwise it is reused as is).
        policy_dir: the snapshot series (default: the package's ``policies/<env>``).
        n_envs: envs stepped in lock step (the data depend on it).
        deterministic: act with the policies' deterministic action instead of sampling.
        ref_episodes: ignored; the reference scores are D4RL's published ones.
        progress: show a tqdm progress bar.

    Returns:
        the dataset folder ``ROOT/torchrl_lpt/<name>-v0``.
    """
    env, kind = _parse(name)
    ds_id = dataset_id(name)
    if steps is not None and int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    index, folder = load_policy_index(env, policy_dir)
    size = int(steps) if steps is not None else (DEFAULT_STEPS[name] or int(index["medium_env_steps"]))
    if minari_io.dataset_exists(ds_id, root) and not force:
        stored = minari_io.read_metadata(ds_id, root).get("torchrl_lpt", {})
        asked = {"steps": size, "seed": seed, "n_envs": n_envs, "deterministic": deterministic}
        differs = {k: (stored.get(k), v) for k, v in asked.items() if stored.get(k) != v}
        note = f" (stored vs asked: {differs}; pass force=True / --force to regenerate)" if differs else ""
        print(f"reusing {ds_id} at {minari_io.dataset_path(ds_id, root)}{note}")
        return minari_io.dataset_path(ds_id, root)

    env_id = index["env_id"]
    segments = schedule(index, kind, size)
    start = time.perf_counter()
    episodes = rollout(env_id, segments, size, policy_dir=folder, seed=seed, n_envs=n_envs,
                       deterministic=deterministic, progress=progress)
    steps_per_s = size / (time.perf_counter() - start)
    returns = [float(ep["rewards"].sum()) for ep in episodes]
    lengths = [len(ep["rewards"]) for ep in episodes]
    n_term = sum(bool(ep["terminations"][-1]) for ep in episodes)
    evals = {s["file"]: s["eval_return"] for s in index["snapshots"]}
    ref_min, ref_max = D4RL_REF_SCORES[env]
    settings = {
        "generator": "locomotion", "name": name, "kind": kind, "env_id": env_id, "steps": size, "seed": seed,
        "n_envs": n_envs, "deterministic": deterministic, "policy_dir": str(folder),
        "schedule": [{"first_step": s, "policy": f or "uniform random", "eval_return": evals.get(f)} for s, f in segments],
        "medium_snapshot": index["medium"], "medium_eval_return": index["medium_eval_return"],
        "medium_env_steps": index["medium_env_steps"], "sac_config": index.get("sac_config"),
        "return_scale": LPT_RETURN_SCALES[env], "d4rl_size": D4RL_SIZES[name],
        "trajectories": len(episodes), "terminated": n_term, "truncated": len(episodes) - n_term,
        "return_stats": minari_io.describe(returns), "length_stats": minari_io.describe(lengths),
        "steps_per_second": steps_per_s,
    }
    metadata = {
        "ref_min_score": ref_min, "ref_max_score": ref_max,
        "algorithm_name": f"SAC (TorchRL), D4RL {kind} recipe from shipped snapshots",
        "description": f"{name}: D4RL's {kind} recipe on gymnasium {env_id}, regenerated by torchrl_lpt "
                       "(reference scores: D4RL's published random / expert returns)",
        "torchrl_lpt": settings,
    }
    data_env = gym.make(env_id)
    path = minari_io.write_minari_dataset(
        ds_id, episodes, root=root, observation_space=data_env.observation_space,
        action_space=data_env.action_space, env_spec=data_env.spec, eval_env_spec=data_env.spec,
        metadata=metadata, force=force,
    )
    r = settings["return_stats"]
    print(f"{ds_id}: {size:,} steps at {steps_per_s:,.0f} steps/s, {len(episodes):,} trajectories "
          f"({n_term} terminated); return mean {r['mean']:.1f} std {r['std']:.1f} max {r['max']:.1f} "
          f"(normalised mean {100 * (r['mean'] - ref_min) / (ref_max - ref_min):.1f})")
    return path
