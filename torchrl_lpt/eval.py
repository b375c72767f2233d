"""Evaluation: episodes of a policy in batched TorchRL envs -> returns, normalised scores, success rate.

:func:`evaluate` runs ``episodes`` episodes of any TensorDict policy (an
:class:`~torchrl_lpt.actor.LPTActor`, the DT baseline, a TorchRL actor) in
``n_envs`` copies of an env (``ParallelEnv`` workers, or a ``SerialEnv``), each
round with ``env.rollout(max_steps, policy, break_when_any_done=False)`` and
counting the first episode of every env. Policies that keep per-episode state
(``make_tensordict_primer()``) get their primer and an ``InitTracker``
appended to the batched env, so every reset re-plans.

Scores: ``normalized_score`` of :mod:`torchrl_lpt.data.references` when
reference scores are given, else raw returns only (labelled as such). A success
rate is reported only where the env defines success: a ``success`` entry in the
gymnasium env's ``info`` (PointMaze, AntMaze) is read into the rollout; locomotion
envs have none, so their success is None rather than ``reward > 0``.
"""
from __future__ import annotations

import contextlib
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.gym_like import BaseInfoDictReader

from .data.references import normalized_score

__all__ = ["EvalResult", "evaluate", "episode_success", "mean_std", "bootstrap_ci", "aggregate_seeds", "keep_num_threads"]


@contextlib.contextmanager
def keep_num_threads():
    """Restore ``torch.get_num_threads()`` on exit, whatever the body did to it.

    TorchRL 0.15's ``BatchedEnvBase.close()`` (``SerialEnv`` and ``ParallelEnv``) calls
    ``torch.set_num_threads(min(cpu_count, get_num_threads() + num_workers))``: after the
    first evaluation every later matmul of the process would run on more OpenMP threads
    than asked for, which on a shared 2-core machine spin-waits and runs 3-20x slower.
    """
    n = torch.get_num_threads()
    try:
        yield
    finally:
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)


@dataclass
class EvalResult:
    """Per-episode outcome of :func:`evaluate`.

    Attributes:
        returns: ``[episodes]`` undiscounted returns.
        lengths: ``[episodes]`` steps until the episode ended (or ``max_steps``).
        success: ``[episodes]`` bool (goal tasks), or None.
        normalized: ``[episodes]`` D4RL normalised scores (0 random, 100 expert), or None
            when no reference scores were given.
        rollouts: the raw rollout tensordicts ``[n_envs, max_steps]`` (when asked for).
    """

    returns: np.ndarray
    lengths: np.ndarray
    success: np.ndarray | None = None
    normalized: np.ndarray | None = None
    ref_scores: tuple[float, float] | None = None
    wall_time: float = 0.0
    rollouts: list = field(default_factory=list, repr=False)

    @property
    def score(self) -> float:
        """Mean normalised score if references were given, else the mean raw return."""
        return float(np.mean(self.normalized if self.normalized is not None else self.returns))

    @property
    def score_label(self) -> str:
        return "normalized score" if self.normalized is not None else "raw return (no reference scores)"

    def summary(self, prefix: str = "eval/") -> dict:
        """Flat metrics for a logger: mean/std of return, normalised score, success rate, length."""
        out = {f"{prefix}return_mean": float(self.returns.mean()), f"{prefix}return_std": float(self.returns.std()),
               f"{prefix}length_mean": float(self.lengths.mean())}
        if self.normalized is not None:
            out[f"{prefix}normalized_score"] = float(self.normalized.mean())
            out[f"{prefix}normalized_score_std"] = float(self.normalized.std())
        if self.success is not None:
            out[f"{prefix}success_rate"] = float(self.success.mean())
        return out


class _SuccessReader(BaseInfoDictReader):
    """``info["success"]`` -> ``success`` ``[1]`` bool (False where an info lacks it)."""

    def __call__(self, info_dict, tensordict):
        return tensordict.set("success", torch.tensor([bool(info_dict.get("success", False))]))

    @property
    def info_spec(self):
        return Composite(success=Unbounded(shape=(1,), dtype=torch.bool), shape=[])


def _read_success(env):
    """Register the gymnasium env's ``info["success"]`` as a ``success`` key ``[1]`` bool, if it has one.

    TorchRL's ``GymWrapper`` reads no ``info`` entry unless told; mazes report their
    goal there. Envs that are not gym wrappers, or whose reset info has no
    ``success``, are returned unchanged.
    """
    from torchrl.envs import TransformedEnv

    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    gym_env = getattr(base, "_env", None)
    if not hasattr(base, "set_info_dict_reader") or gym_env is None or "success" in env.observation_spec.keys():
        return env
    _, info = gym_env.reset()  # evaluate() reseeds the envs afterwards
    if not isinstance(info, dict) or "success" not in info:
        return env
    base.set_info_dict_reader(_SuccessReader())
    if env is not base:
        env.empty_cache()  # transforms cached the specs before "success" existed
    return env


def _with_success(env_factory: Callable):
    return _read_success(env_factory())


def _batched_env(env_factory: Callable, n_envs: int, parallel: bool, policy, success_from: str | None = None):
    from torchrl.envs import InitTracker, ParallelEnv, SerialEnv, TransformedEnv

    cls = ParallelEnv if (parallel and n_envs > 1) else SerialEnv
    if success_from in ("auto", "info"):  # module-level partial: ParallelEnv workers unpickle it
        env_factory = functools.partial(_with_success, env_factory)
    base = cls(n_envs, env_factory)
    env = TransformedEnv(base, InitTracker())
    primer = getattr(policy, "make_tensordict_primer", None)
    if primer is not None:
        env.append_transform(primer())
    return env


def episode_success(rollout: TensorDictBase, valid: torch.Tensor, success_from: str | None) -> torch.Tensor | None:
    """Whether each env reached its goal during its first episode: ``[n_envs]`` bool, or None."""
    if success_from is None:
        return None
    nxt = rollout.get("next")
    has_info = "success" in nxt.keys()
    if success_from == "reward":
        flag = nxt.get("reward").reshape(valid.shape) > 0
    elif has_info:
        flag = nxt.get("success").reshape(valid.shape).bool()
    elif success_from == "info":
        raise KeyError("success_from='info' but the env emits no ('next', 'success') key (nor info['success'])")
    else:  # "auto" on an env without a notion of success (locomotion): no success rate
        return None
    return (flag & valid).any(-1)


@keep_num_threads()  # TorchRL raises the thread count when the batched env closes
def evaluate(
    policy,
    env_factory: Callable,
    *,
    episodes: int = 10,
    n_envs: int = 5,
    seed: int = 0,
    ref_scores: Sequence[float] | None = None,
    max_steps: int = 1000,
    parallel: bool = True,
    success_from: str | None = "auto",
    keep_rollouts: bool = False,
    progress: bool = False,
) -> EvalResult:
    """Run ``episodes`` episodes of ``policy`` and score them.

    Args:
        policy: a TensorDict policy reading ``observation`` (and ``is_init`` / its state
            keys, when it has ``make_tensordict_primer``) and writing ``action``.
        env_factory: picklable ``() -> EnvBase`` (e.g. ``functools.partial(make_pointmaze_torchrl_env,
            "maze2d-umaze")``); ParallelEnv workers call it in their own process.

    Keyword Args:
        episodes: number of episodes (rounded up to whole rounds of ``n_envs``, then cut).
        n_envs: envs stepped together.
        seed: seeds the envs (``env.set_seed``; env ``i`` gets a seed derived from it) and torch
            (sampling of plans and actions).
        ref_scores: ``(ref_min, ref_max)`` of the env; gives normalised scores.
        max_steps: steps per round, at least the env's horizon (an episode not done by then
            counts as ended there).
        parallel: ``ParallelEnv`` (one worker process per env) or ``SerialEnv``.
        success_from: ``"auto"`` (the env's ``success``, from its rollout key or gymnasium
            ``info["success"]``, where it has one; else no success rate), ``"info"`` (the same,
            an error without one), ``"reward"`` (``reward > 0`` at some step), or None.
        keep_rollouts: keep each round's rollout tensordict in the result.
        progress: a tqdm bar over the env steps (the rounds' steps in all); the results do not depend on it.

    Returns:
        an :class:`EvalResult`.
    """
    if episodes < 1 or n_envs < 1 or max_steps < 1:
        raise ValueError(f"episodes, n_envs and max_steps must be >= 1, got {episodes}, {n_envs}, {max_steps}")
    if ref_scores is not None:
        ref_scores = (float(ref_scores[0]), float(ref_scores[1]))
        if not ref_scores[1] > ref_scores[0]:
            raise ValueError(f"ref_scores must be (ref_min, ref_max) with ref_max > ref_min, got {ref_scores}")
    n_envs = min(n_envs, episodes)
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    if success_from not in (None, "auto", "info", "reward"):
        raise ValueError(f"success_from must be 'auto', 'info', 'reward' or None, got {success_from!r}")
    env = _batched_env(env_factory, n_envs, parallel, policy, success_from)
    returns, lengths, successes, rollouts = [], [], [], []
    was_training = getattr(policy, "training", False)
    if hasattr(policy, "eval"):
        policy.eval()
    try:
        env.set_seed(seed)
        rounds = math.ceil(episodes / n_envs)
        from tqdm.auto import tqdm

        bar = tqdm(total=rounds * max_steps, desc=f"evaluation ({episodes} episodes)", unit="step", leave=False,
                   disable=not progress)
        for _ in range(rounds):
            with torch.no_grad():
                roll = env.rollout(max_steps, policy, break_when_any_done=False, auto_reset=True,
                                   callback=lambda *_: bar.update())
            done = roll.get(("next", "done")).reshape(n_envs, -1).bool()  # [n_envs, T]
            # steps of the first episode: up to and including the first done
            before = torch.cumsum(done.long(), -1) - done.long()
            valid = before == 0
            reward = roll.get(("next", "reward")).reshape(n_envs, -1)
            returns.append((reward * valid).sum(-1))
            lengths.append(valid.sum(-1))
            s = episode_success(roll, valid, success_from)
            if s is not None:
                successes.append(s)
            if keep_rollouts:
                rollouts.append(roll)
        bar.close()
    finally:
        env.close(raise_if_closed=False)
        if was_training and hasattr(policy, "train"):
            policy.train()
    returns = torch.cat(returns)[:episodes].double().numpy()
    lengths = torch.cat(lengths)[:episodes].numpy()
    success = torch.cat(successes)[:episodes].numpy() if successes else None
    normalized = None if ref_scores is None else normalized_score(returns, *ref_scores)
    return EvalResult(returns=returns, lengths=lengths, success=success, normalized=normalized,
                      ref_scores=ref_scores, wall_time=time.perf_counter() - t0, rollouts=rollouts)


def mean_std(values) -> tuple[float, float]:
    """Mean and (population) standard deviation of per-seed values."""
    values = np.asarray(list(values), dtype=np.float64)
    if not len(values):
        raise ValueError("mean_std needs at least one value")
    return float(values.mean()), float(values.std())


def bootstrap_ci(values, level: float = 0.95, n_resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of per-seed values (resampling seeds with replacement).

    With one value the interval is ``(nan, nan)``: one seed gives no spread.
    """
    values = np.asarray(list(values), dtype=np.float64)
    if not len(values):
        raise ValueError("bootstrap_ci needs at least one value")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if len(values) == 1:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (n_resamples, len(values)))].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def aggregate_seeds(results: Sequence[EvalResult]) -> dict:
    """Mean +- std over seeds of each seed's mean score (and success rate), the paper's reporting,
    and the 95 % bootstrap interval of the mean score over seeds (``score_ci95``)."""
    if not results:
        raise ValueError("aggregate_seeds needs at least one EvalResult")
    score = mean_std(r.score for r in results)
    ci = bootstrap_ci([r.score for r in results])
    out = {"score_mean": score[0], "score_std": score[1], "score_ci95": ci, "n_seeds": len(results),
           "score_label": results[0].score_label,
           "episodes_per_seed": int(len(results[0].returns))}
    ret = mean_std(float(r.returns.mean()) for r in results)
    out.update(return_mean=ret[0], return_std=ret[1])
    if all(r.success is not None for r in results):
        sr = mean_std(float(r.success.mean()) for r in results)
        out.update(success_mean=sr[0], success_std=sr[1])
    return out
