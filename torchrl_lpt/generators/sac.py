"""SAC behaviour policies, the D4RL recipe: train, snapshot at every evaluation, stop at *medium*.

    python -m torchrl_lpt.generators.sac --env Hopper-v5 --out DIR [--resume] [--steps N]
    python -m torchrl_lpt.generators.sac export DIR [--to FOLDER] [--medium SNAPSHOT] [--max-snapshots K]
    python -m torchrl_lpt.generators.sac pack DIR TO [--snapshots K]

D4RL's locomotion *medium* data come from a SAC policy early-stopped at about a
third of expert return, and *medium-replay* is that run's replay buffer up to
then. This module is the training half: TorchRL's :class:`~torchrl.objectives.SACLoss`
(two Q-nets, soft target updates, learned temperature), a :class:`~torchrl.collectors.Collector`
(``init_random_frames`` of uniform warm-up) and a :class:`~torchrl.data.ReplayBuffer`.

Every ``eval_every`` env steps (and once before training) the actor is rounded to
fp16, written as a snapshot ``DIR/snapshots/step_NNNNNNN.pt`` (weights only,
about 140 kB for 256x2), and *that* rounded actor is evaluated deterministically
on ``eval_episodes`` episodes; the row goes to ``DIR/eval.csv``. The first
snapshot whose return reaches ``medium_return`` (default: 1/3 of D4RL's expert
reference, :func:`medium_return`) is *medium*: it is recorded in
``DIR/medium.json`` and training stops there (``stop_at_medium``).
:func:`export` then copies the snapshot series up to medium into the package
(``policies/<env>/``), from which :mod:`.locomotion` rebuilds the datasets.

Resumable: ``DIR/checkpoint.pt`` (atomic) holds the networks, the three
optimizers, the filled part of the replay buffer and its cursor, the
collector's counters, the step / update counters and the RNG states; it is
written every ``checkpoint_minutes``, at the end, and on SIGINT / SIGTERM.
Each training episode ``i`` starts from ``reset(seed=seed + i)``
(:class:`SeededResets`), so a resumed run restarts the episode that was under
way from the same initial state; when a checkpoint falls on an episode
boundary the resumed run is the uninterrupted one, step for step.

A run longer than one machine's life: :func:`pack` copies it without the replay buffer (a few MB: the
checkpoint's networks, optimisers and counters, the logs and a few snapshots), small enough to commit;
``--resume`` on that folder goes on with an empty buffer that the policy refills.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from ..eval import evaluate, keep_num_threads
from ..serialization import atomic_save, replace_dir, safe_load
from ..data.references import D4RL_REF_SCORES
from ..envs.antgoal import register as _register_antgoal

_register_antgoal()  # torchrl_lpt/AntGoal-v0, the AntMaze behaviour policy's task (envs/antgoal.py)

__all__ = [
    "SACConfig",
    "SeededResets",
    "make_env",
    "make_actor",
    "make_qvalue",
    "medium_return",
    "load_snapshot",
    "snapshot_actor",
    "read_eval_log",
    "train",
    "export",
    "pack",
    "env_key",
    "POLICY_ROOT",
]

POLICY_ROOT = Path(__file__).resolve().parent / "policies"  # shipped snapshot series, one folder per env
MEDIUM_FRACTION = 1 / 3  # D4RL: medium = early-stopped at about a third of expert
EVAL_COLUMNS = ["env_steps", "updates", "wall_s", "updates_per_s", "env_steps_per_s", "eval_return", "eval_std",
                "eval_normalized", "train_return", "alpha", "loss_qvalue", "loss_actor", "entropy", "snapshot"]
# Fields that may change when a run is resumed; any other differing field is refused.
RESUMABLE_FIELDS = ("total_steps", "checkpoint_minutes", "stop_at_medium")


@dataclass
class SACConfig:
    """One SAC run. Defaults: the usual MuJoCo settings (Haarnoja et al. 2018, TorchRL's sota SAC).

    Attributes:
        env_id: a registered gymnasium env with a ``Box`` action space (``Hopper-v5``).
        total_steps: env-step budget (the run also stops at medium, see ``stop_at_medium``).
        init_random_steps: uniform random warm-up steps before the first update.
        frames_per_batch: env steps per collector batch; updates and checkpoints happen between batches.
        updates_per_step: gradient updates per env step (UTD ratio).
        batch_size, buffer_size, hidden, lr, gamma, tau, alpha_init: SAC hyperparameters
            (``hidden``: hidden layer widths of the actor and of each Q-net).
        eval_every: env steps between evaluations (a multiple of ``frames_per_batch``).
        eval_episodes: deterministic episodes per evaluation.
        eval_max_steps: steps per evaluation episode (None: the env's time limit).
        medium_return: eval return that defines *medium* (None: :func:`medium_return` of the env, if known).
        stop_at_medium: stop once a snapshot reaches ``medium_return``.
        checkpoint_minutes: wall-clock minutes between checkpoints.
        seed: seeds torch, the training episodes' resets and the evaluations.
    """

    env_id: str = "Hopper-v5"
    total_steps: int = 1_000_000
    init_random_steps: int = 10_000
    frames_per_batch: int = 1000
    updates_per_step: float = 1.0
    batch_size: int = 256
    buffer_size: int = 1_000_000
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    alpha_init: float = 1.0
    eval_every: int = 5000
    eval_episodes: int = 5
    eval_max_steps: int | None = None
    medium_return: float | None = None
    stop_at_medium: bool = True
    checkpoint_minutes: float = 5.0
    seed: int = 0
    extra: dict = field(default_factory=dict)  # free-form notes stored with the run

    def validate(self) -> "SACConfig":
        """Raise ``ValueError`` naming the first bad field; returns self (``hidden`` as a tuple)."""
        self.hidden = tuple(int(h) for h in self.hidden)
        try:
            spec = gym.spec(self.env_id)
        except gym.error.Error as err:
            raise ValueError(f"env_id {self.env_id!r} is not a registered gymnasium env ({err})") from None
        positive = {k: getattr(self, k) for k in ("total_steps", "frames_per_batch", "batch_size", "buffer_size",
                                                   "eval_every", "eval_episodes")}
        bad = {k: v for k, v in positive.items() if not v >= 1}
        if bad or not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"SACConfig: these must be >= 1: {bad or {'hidden': self.hidden}}")
        for k in ("total_steps", "eval_every", "init_random_steps"):
            if getattr(self, k) % self.frames_per_batch:
                raise ValueError(f"SACConfig.{k} ({getattr(self, k)}) must be a multiple of frames_per_batch "
                                 f"({self.frames_per_batch}): updates, evaluations and checkpoints happen between batches")
        if self.init_random_steps < 0 or self.updates_per_step <= 0 or self.lr <= 0:
            raise ValueError(f"SACConfig: init_random_steps >= 0, updates_per_step > 0 and lr > 0 are required, got "
                             f"{self.init_random_steps}, {self.updates_per_step}, {self.lr}")
        if not (0 < self.gamma <= 1 and 0 < self.tau <= 1):
            raise ValueError(f"SACConfig: gamma and tau must lie in (0, 1], got {self.gamma}, {self.tau}")
        if self.eval_max_steps is not None and self.eval_max_steps < 1:
            raise ValueError(f"SACConfig.eval_max_steps must be >= 1 or None, got {self.eval_max_steps}")
        if self.checkpoint_minutes <= 0:
            raise ValueError(f"SACConfig.checkpoint_minutes must be > 0, got {self.checkpoint_minutes}")
        if spec.max_episode_steps is None:
            raise ValueError(f"env {self.env_id!r} has no time limit (max_episode_steps); evaluation needs one")
        return self

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d


def medium_return(env_id: str, fraction: float = MEDIUM_FRACTION) -> float | None:
    """``fraction`` of D4RL's expert reference return for a locomotion env id, None if it has none.

    ``"Hopper-v5"`` -> 1078.1 (3234.3 / 3); Walker2d 1530.8, HalfCheetah 4045.0.
    """
    key = gym.spec(env_id).name.lower() if env_id in gym.registry else env_id.split("-")[0].lower()
    refs = D4RL_REF_SCORES.get(key)
    return None if refs is None else fraction * refs[1]


class SeededResets(gym.Wrapper):
    """Episode ``i`` starts from ``reset(seed=base_seed + i)`` (an explicit ``seed`` is honoured).

    ``episode`` is the index the next unseeded reset will use; setting it replays an episode's start.
    """

    def __init__(self, env: gym.Env, base_seed: int):
        super().__init__(env)
        self.base_seed = int(base_seed)
        self.episode = 0

    def reset(self, *, seed=None, options=None):
        if seed is None:
            seed = self.base_seed + self.episode
            self.episode += 1
        return self.env.reset(seed=seed, options=options)


def make_env(env_id: str, seed: int | None = None):
    """TorchRL env of ``env_id``: ``GymWrapper`` + ``DoubleToFloat`` (float32 ``observation``).

    With ``seed``, resets go through :class:`SeededResets` (the training env); without, it is
    an ordinary env (``set_seed`` seeds it, as :func:`~torchrl_lpt.eval.evaluate` does).
    """
    env = gym.make(env_id)
    return _torchrl_env(env if seed is None else SeededResets(env, seed))


def _torchrl_env(env: gym.Env):
    from torchrl.envs import DoubleToFloat, GymWrapper, TransformedEnv

    return TransformedEnv(GymWrapper(env), DoubleToFloat())


def _mlp(n_in: int, n_out: int, hidden) -> nn.Module:
    from torchrl.modules import MLP

    return MLP(in_features=n_in, out_features=n_out, num_cells=list(hidden), activation_class=nn.ReLU)


def make_actor(obs_dim: int, action_low, action_high, hidden=(256, 256)):
    """The SAC actor: ``observation [*, obs_dim]`` -> MLP -> ``loc, scale`` -> ``TanhNormal`` in ``[low, high]``.

    Its ``module[0]`` (a ``TensorDictModule`` around the MLP + ``NormalParamExtractor``)
    holds every weight, so a snapshot is that module's ``state_dict``.
    """
    from tensordict.nn import TensorDictModule
    from torchrl.data import Bounded
    from torchrl.modules import NormalParamExtractor, ProbabilisticActor, TanhNormal

    low = torch.as_tensor(action_low, dtype=torch.float32)
    high = torch.as_tensor(action_high, dtype=torch.float32)
    if low.shape != high.shape or low.ndim != 1 or not bool((high > low).all()):
        raise ValueError(f"make_actor: action bounds must be 1-D with high > low, got {low} and {high}")
    net = nn.Sequential(_mlp(obs_dim, 2 * low.numel(), hidden), NormalParamExtractor())
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], spec=Bounded(low, high, low.shape), distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high}, return_log_prob=False,
    )


def make_qvalue(obs_dim: int, act_dim: int, hidden=(256, 256)):
    """One Q-net: ``(observation, action)`` -> MLP -> ``state_action_value [*, 1]``."""
    from torchrl.modules import ValueOperator

    class _Q(nn.Module):
        def __init__(self):
            super().__init__()
            self.mlp = _mlp(obs_dim + act_dim, 1, hidden)

        def forward(self, observation, action):
            return self.mlp(torch.cat([observation, action], -1))

    return ValueOperator(_Q(), in_keys=["observation", "action"])


# ------------------------------------------------------------------------------------------ snapshots
def snapshot_actor(actor, *, env_id: str, hidden, env_steps: int, updates: int) -> dict:
    """An fp16 copy of the actor's weights with what is needed to rebuild it (:func:`load_snapshot`)."""
    spec = actor.spec["action"] if "action" in actor.spec.keys() else actor.spec
    return {
        "format": "torchrl_lpt.sac_actor/1", "env_id": env_id, "hidden": list(hidden),
        "obs_dim": int(actor.module[0].module[0][0].in_features),
        "action_low": spec.space.low.tolist(), "action_high": spec.space.high.tolist(),
        "env_steps": int(env_steps), "updates": int(updates),
        "weights": {k: v.detach().to(torch.float16).clone() for k, v in actor.module[0].state_dict().items()},
    }


def load_snapshot(snapshot):
    """Rebuild a float32 actor (:func:`make_actor`) from a snapshot dict or a path to one.

    Returns:
        ``(actor, snapshot_dict)``; the actor is in eval mode.
    """
    if not isinstance(snapshot, dict):
        path = Path(snapshot)
        if not path.is_file():
            raise FileNotFoundError(f"no SAC snapshot at {path}")
        snapshot = safe_load(path)
    if not isinstance(snapshot, dict) or snapshot.get("format") != "torchrl_lpt.sac_actor/1":
        raise ValueError(f"not a torchrl_lpt SAC actor snapshot (format {snapshot.get('format') if isinstance(snapshot, dict) else type(snapshot)})")
    actor = make_actor(snapshot["obs_dim"], snapshot["action_low"], snapshot["action_high"], snapshot["hidden"])
    actor.module[0].load_state_dict({k: v.float() for k, v in snapshot["weights"].items()})
    return actor.eval(), snapshot


# ------------------------------------------------------------------------------------------ logs
def read_eval_log(out) -> list[dict]:
    """Rows of ``OUT/eval.csv`` (numbers as floats, ``env_steps`` / ``updates`` as ints)."""
    path = Path(out) / "eval.csv"
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k, v in r.items():
            if k == "snapshot":
                continue
            r[k] = int(v) if k in ("env_steps", "updates") else (float(v) if v != "" else math.nan)
    return rows


def _truncate_eval_log(out: Path, env_steps: int) -> None:
    """Drop rows written after the checkpoint being resumed (their steps are redone)."""
    rows = [r for r in read_eval_log(out) if r["env_steps"] <= env_steps]
    _write_eval_log(out, rows)


def _write_eval_log(out: Path, rows: list[dict]) -> None:
    tmp = out / "eval.csv.tmp"
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, EVAL_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(out / "eval.csv")


def _append_eval_log(out: Path, row: dict) -> None:
    path = out / "eval.csv"
    new = not path.is_file()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, EVAL_COLUMNS)
        if new:
            w.writeheader()
        w.writerow(row)


# ------------------------------------------------------------------------------------------ training
_KEEP_KEYS = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
              ("next", "terminated"), ("next", "truncated")]


def _buffer_state(rb) -> dict:
    """The filled rows of the replay buffer (a nested dict of tensors: plain data, no TensorDict to
    unpickle) and its writer's cursor (not the empty tail)."""
    n = len(rb)
    return {"data": rb.storage[:n].clone().to_dict() if n else None, "writer": rb.writer.state_dict()}


def _load_buffer_state(rb, state: dict) -> None:
    from tensordict import TensorDict

    if state["data"] is not None:
        rb.extend(TensorDict(state["data"]).auto_batch_size_(batch_dims=1))  # [rows], the columns' first dim
    rb.writer.load_state_dict(state["writer"])


def _numpy_rng_state(saved) -> tuple:
    """``np.random.get_state()`` back from a checkpoint, where its key array is a tensor (atomic_save's to_plain)."""
    return tuple(v.numpy() if isinstance(v, torch.Tensor) else v for v in saved)


class _StopRequest:
    """SIGINT / SIGTERM set a flag; the loop checkpoints at the next batch boundary and returns."""

    def __init__(self):
        self.requested = False
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: no handler, the flag stays False
                pass
        return self

    def _handle(self, signum, frame):
        if self.requested:  # second signal: give up at once
            raise KeyboardInterrupt
        self.requested = True
        print(f"\nsignal {signum}: checkpointing at the end of this batch, then stopping", flush=True)

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False


def _check_resumable(saved: dict, cfg: SACConfig, out: Path) -> None:
    now, defaults = cfg.to_dict(), SACConfig().to_dict()
    # a field the checkpoint predates counts as its default
    diffs = {k: (saved.get(k, defaults[k]), now[k]) for k in now
             if k not in RESUMABLE_FIELDS and saved.get(k, defaults[k]) != now[k]}
    if diffs:
        raise ValueError(f"--resume: {out}/checkpoint.pt was trained with other settings "
                         f"(checkpoint vs asked: {diffs}); only {list(RESUMABLE_FIELDS)} may change on resume")


def _evaluate_snapshot(snapshot: dict, cfg: SACConfig, index: int) -> np.ndarray:
    """Deterministic returns of the (fp16-rounded) snapshot actor, ``[eval_episodes]``.

    The training RNG is left untouched (``fork_rng``): evaluating does not change the run.
    """
    from functools import partial

    from torchrl.envs.utils import ExplorationType, set_exploration_type

    actor, _ = load_snapshot(snapshot)
    horizon = cfg.eval_max_steps or gym.spec(cfg.env_id).max_episode_steps
    with torch.random.fork_rng(), set_exploration_type(ExplorationType.DETERMINISTIC):
        result = evaluate(actor, partial(make_env, cfg.env_id), episodes=cfg.eval_episodes,
                          n_envs=cfg.eval_episodes, seed=cfg.seed + 10_000_000 + index, max_steps=horizon,
                          parallel=False, success_from=None)
    return np.asarray(result.returns, dtype=np.float64)


def train(cfg: SACConfig, out, *, resume: bool = False, progress: bool = True, log=print) -> dict:
    """Train SAC on ``cfg.env_id`` into folder ``out`` (see the module docstring for its layout).

    Args:
        cfg: the run's settings (validated before anything is built).
        out: the run folder (created).

    Keyword Args:
        resume: continue ``out/checkpoint.pt`` if there is one (else start); without it a
            folder that already holds a checkpoint is refused.
        progress: show a tqdm bar.
        log: where the one-line-per-evaluation reports go.

    Returns:
        ``{"env_steps", "updates", "wall_s", "medium" (dict or None), "stopped" (why), "out"}``.
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators
    from tqdm.auto import tqdm

    cfg = dataclasses.replace(cfg).validate()  # a copy: the caller's config is left as given
    if cfg.medium_return is None:
        cfg.medium_return = medium_return(cfg.env_id)
    out = Path(out)
    ckpt_path = out / "checkpoint.pt"
    state = None
    if ckpt_path.is_file():
        if not resume:
            raise FileExistsError(f"{out} already holds a SAC run ({ckpt_path}); pass resume=True / --resume to "
                                  "continue it, or choose another output folder")
        state = safe_load(ckpt_path)  # tensors and plain data only: opening a shared run runs no code
        _check_resumable(state["config"], cfg, out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "snapshots").mkdir(exist_ok=True)
    if state is None:
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))

    with keep_num_threads():
        torch.manual_seed(cfg.seed)
        seeded = SeededResets(gym.make(cfg.env_id), cfg.seed)  # make_env(cfg.env_id, seed=cfg.seed), its wrapper kept
        env = _torchrl_env(seeded)
        obs_dim = env.observation_spec["observation"].shape[-1]
        action_spec = env.action_spec
        if not hasattr(action_spec, "space") or not hasattr(action_spec.space, "low"):
            raise ValueError(f"env {cfg.env_id!r}: SAC needs a continuous (Box) action space, got {action_spec}")
        actor = make_actor(obs_dim, action_spec.space.low, action_spec.space.high, cfg.hidden)
        qvalue = make_qvalue(obs_dim, action_spec.shape[-1], cfg.hidden)
        loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", alpha_init=cfg.alpha_init,
                       target_entropy="auto", delay_qvalue=True, action_spec=action_spec)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        target_updater = SoftUpdate(loss, tau=cfg.tau)
        optim = {
            "actor": torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=cfg.lr),
            "qvalue": torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=cfg.lr),
            "alpha": torch.optim.Adam([loss.log_alpha], lr=cfg.lr),
        }
        rb = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
        counters = {"env_steps": 0, "updates": 0, "wall_s": 0.0, "evals": 0}
        medium = None
        if state is not None:
            loss.load_state_dict(state["loss"])
            for k, opt in optim.items():
                opt.load_state_dict(state["optim"][k])
            if state["buffer"] is not None:
                _load_buffer_state(rb, state["buffer"])
            else:  # a packed run (:func:`pack`): the networks, optimisers and counters, no transitions
                log(f"[{cfg.env_id}] {ckpt_path} holds no replay buffer (a packed run): it refills from here, "
                    f"updates go on from {int(state['counters']['updates']):,}")
            counters = dict(state["counters"])
            medium = state["medium"]
            seeded.episode = state["episode"]  # replay the start of the episode that was under way
            _truncate_eval_log(out, counters["env_steps"])
        collector = Collector(env, actor, frames_per_batch=cfg.frames_per_batch, total_frames=cfg.total_steps,
                              init_random_frames=cfg.init_random_steps, auto_register_policy_transforms=False)
        if state is not None:
            collector.load_state_dict(state["collector"])
            torch.set_rng_state(state["rng"]["torch"])
            np.random.set_state(_numpy_rng_state(state["rng"]["numpy"]))

        def save_checkpoint(episode_index: int):
            atomic_save({
                "config": cfg.to_dict(), "loss": loss.state_dict(),
                "optim": {k: o.state_dict() for k, o in optim.items()}, "buffer": _buffer_state(rb),
                "collector": collector.state_dict(), "counters": dict(counters), "medium": medium,
                "episode": episode_index, "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state()},
            }, ckpt_path)

        def evaluate_now(interval: dict) -> dict:
            nonlocal medium
            snap = snapshot_actor(actor, env_id=cfg.env_id, hidden=cfg.hidden, env_steps=counters["env_steps"],
                                  updates=counters["updates"])
            returns = _evaluate_snapshot(snap, cfg, counters["evals"])
            counters["evals"] += 1
            snap.update(eval_return=float(returns.mean()), eval_returns=returns.tolist())
            name = f"step_{counters['env_steps']:07d}.pt"
            atomic_save(snap, out / "snapshots" / name)
            refs = D4RL_REF_SCORES.get(gym.spec(cfg.env_id).name.lower())
            norm = "" if refs is None else 100 * (returns.mean() - refs[0]) / (refs[1] - refs[0])
            row = {"env_steps": counters["env_steps"], "updates": counters["updates"],
                   "wall_s": round(counters["wall_s"], 1), "snapshot": name,
                   "eval_return": float(returns.mean()), "eval_std": float(returns.std()), "eval_normalized": norm,
                   **interval}
            _append_eval_log(out, row)
            if medium is None and cfg.medium_return is not None and returns.mean() >= cfg.medium_return:
                medium = {"snapshot": name, "env_steps": counters["env_steps"], "updates": counters["updates"],
                          "eval_return": float(returns.mean()), "medium_return": cfg.medium_return,
                          "wall_s": counters["wall_s"]}
                (out / "medium.json").write_text(json.dumps({**medium, "config": cfg.to_dict()}, indent=2))
            log(f"[{cfg.env_id}] steps {counters['env_steps']:,} updates {counters['updates']:,} "
                f"eval {returns.mean():.1f} ± {returns.std():.1f}"
                + (f" ({norm:.1f} normalised)" if norm != "" else "")
                + f" | {interval.get('updates_per_s', 0) or 0:.1f} updates/s, "
                  f"{interval.get('env_steps_per_s', 0) or 0:.1f} env steps/s wall"
                + (" | MEDIUM reached" if medium and medium["snapshot"] == name else ""))
            return row

        interval = {"t0": time.perf_counter(), "update_s": 0.0, "updates": 0, "steps": 0, "returns": [],
                    "last": {}}

        def interval_stats() -> dict:
            dt = time.perf_counter() - interval["t0"]
            stats = {"updates_per_s": interval["updates"] / interval["update_s"] if interval["updates"] else "",
                     "env_steps_per_s": interval["steps"] / dt if interval["steps"] else "",
                     "train_return": float(np.mean(interval["returns"])) if interval["returns"] else "",
                     **interval["last"]}
            interval.update(t0=time.perf_counter(), update_s=0.0, updates=0, steps=0, returns=[])
            return stats

        if state is None:
            evaluate_now(interval_stats())  # step 0: the initial weights, the start of the snapshot series

        stopped = "budget"
        if medium is not None and cfg.stop_at_medium:
            stopped = "medium"
        elif counters["env_steps"] >= cfg.total_steps:
            stopped = "budget"
        else:
            bar = tqdm(total=cfg.total_steps, initial=counters["env_steps"], desc=f"SAC {cfg.env_id}",
                       unit="step", disable=not progress, mininterval=1.0 if sys.stderr.isatty() else 30.0)
            last_ckpt = time.perf_counter()
            n_updates = int(round(cfg.frames_per_batch * cfg.updates_per_step))
            episode_return = 0.0  # of the training episode under way (a resumed run restarts it)
            with _StopRequest() as stop:
                t_batch = time.perf_counter()
                for batch in collector:
                    batch = batch.reshape(-1)
                    rb.extend(batch.select(*_KEEP_KEYS))
                    counters["env_steps"] += batch.numel()
                    interval["steps"] += batch.numel()
                    # returns of the training episodes that ended in this batch
                    rewards = batch["next", "reward"].reshape(-1).tolist()
                    dones = batch["next", "done"].reshape(-1).tolist()
                    for r, d in zip(rewards, dones):
                        episode_return += r
                        if d:
                            interval["returns"].append(episode_return)
                            episode_return = 0.0
                    if counters["env_steps"] >= cfg.init_random_steps:  # warm-up done: update
                        t_up = time.perf_counter()
                        for _ in range(n_updates):
                            sample = rb.sample()
                            terms = loss(sample)
                            for opt in optim.values():
                                opt.zero_grad(set_to_none=True)
                            (terms["loss_actor"] + terms["loss_qvalue"] + terms["loss_alpha"]).backward()
                            for opt in optim.values():
                                opt.step()
                            target_updater.step()
                        interval["update_s"] += time.perf_counter() - t_up
                        interval["updates"] += n_updates
                        counters["updates"] += n_updates
                        interval["last"] = {k: float(terms[k].detach())
                                            for k in ("alpha", "loss_qvalue", "loss_actor", "entropy")}
                    now = time.perf_counter()
                    counters["wall_s"] += now - t_batch
                    t_batch = now
                    bar.update(batch.numel())
                    if counters["env_steps"] % cfg.eval_every == 0:
                        row = evaluate_now(interval_stats())
                        bar.set_postfix(eval=f"{row['eval_return']:.0f}", refresh=False)
                        t_batch = time.perf_counter()  # evaluation time is not training wall time
                    at_medium = medium is not None and cfg.stop_at_medium
                    done = at_medium or counters["env_steps"] >= cfg.total_steps or stop.requested
                    if done or time.perf_counter() - last_ckpt >= 60 * cfg.checkpoint_minutes:
                        # the episode under way (just begun if the batch ended on a done) restarts on resume
                        save_checkpoint(seeded.episode - 1)
                        last_ckpt = time.perf_counter()
                    if done:
                        stopped = "medium" if at_medium else ("signal" if stop.requested else "budget")
                        break
            bar.close()
        collector.shutdown()
    summary = {"env_steps": counters["env_steps"], "updates": counters["updates"], "wall_s": counters["wall_s"],
               "medium": medium, "stopped": stopped, "out": str(out)}
    log(f"[{cfg.env_id}] stopped ({stopped}) at {counters['env_steps']:,} env steps, {counters['updates']:,} updates, "
        f"{counters['wall_s'] / 60:.1f} min of training" + (f"; medium = {medium['snapshot']}" if medium else ""))
    return summary


# ------------------------------------------------------------------------------------------ export
def env_key(env_id: str) -> str:
    """``"Hopper-v5"`` -> ``"hopper"``, ``"HalfCheetah-v5"`` -> ``"halfcheetah"`` (the D4RL env names)."""
    return gym.spec(env_id).name.lower()


def _spread(n: int, k: int) -> list[int]:
    """``k`` indices of ``range(n)`` spread evenly, always with the first and the last."""
    if k >= n:
        return list(range(n))
    return sorted({round(i * (n - 1) / (k - 1)) for i in range(k)})


def export(run, to=None, *, medium: str | None = None, max_snapshots: int | None = 25) -> Path:
    """Copy a run's snapshot series up to *medium* into a policy folder (default: the package's).

    Args:
        run: a :func:`train` output folder.
        to: destination folder (default ``POLICY_ROOT/<env>``, e.g. ``.../policies/hopper``); replaced.

    Keyword Args:
        medium: the snapshot file (``step_NNNNNNN.pt``) to ship as medium (default: the run's
            ``medium.json``, the first snapshot that reached ``medium_return``).
        max_snapshots: ship at most this many snapshots, evenly spaced, always with step 0 and
            medium (None: all). Medium-replay uses the shipped series.

    Returns:
        the destination folder, holding the snapshots and ``index.json``.
    """
    run = Path(run)
    rows = read_eval_log(run)
    config_file = run / "config.json"
    if not config_file.is_file() or not rows:
        raise FileNotFoundError(f"{run} is not a SAC run folder (no config.json or no eval.csv rows)")
    cfg = json.loads(config_file.read_text())
    if medium is None:
        medium_file = run / "medium.json"
        if not medium_file.is_file():
            raise FileNotFoundError(f"{run} has not reached medium ({medium_file} missing; last evaluation: "
                                    f"{rows[-1]['eval_return']:.1f} at {rows[-1]['env_steps']:,} steps); "
                                    "pass medium=SNAPSHOT / --medium to ship another snapshot as medium")
        medium = json.loads(medium_file.read_text())["snapshot"]
    names = [r["snapshot"] for r in rows]
    if medium not in names:
        raise ValueError(f"medium={medium!r} is not a snapshot of {run}/eval.csv ({names[0]} ... {names[-1]})")
    rows = rows[: names.index(medium) + 1]
    med = rows[-1]
    if not (run / "snapshots" / medium).is_file():
        raise FileNotFoundError(f"{run}/snapshots/{medium} is missing (a packed run keeps only some snapshots)")
    rows = [r for r in rows if (run / "snapshots" / r["snapshot"]).is_file()]  # a packed run's are a subset
    keep = [rows[i] for i in _spread(len(rows), max_snapshots or len(rows))]
    dest = Path(to) if to is not None else POLICY_ROOT / env_key(cfg["env_id"])
    staging = dest.with_name(f".{dest.name}.staging")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    for r in keep:
        shutil.copy2(run / "snapshots" / r["snapshot"], staging / r["snapshot"])
    index = {
        "env_id": cfg["env_id"], "medium": medium, "medium_env_steps": med["env_steps"],
        "medium_eval_return": med["eval_return"], "medium_return": cfg.get("medium_return"),
        "init_random_steps": cfg["init_random_steps"], "eval_every": cfg["eval_every"],
        "eval_episodes": cfg["eval_episodes"], "training_wall_s": med["wall_s"],
        "snapshots": [{"file": r["snapshot"], "env_steps": r["env_steps"], "updates": r["updates"],
                       "eval_return": r["eval_return"], "eval_std": r["eval_std"]} for r in keep],
        "sac_config": cfg,
    }
    (staging / "index.json").write_text(json.dumps(index, indent=2))
    return replace_dir(staging, dest)


def pack(run, to, *, snapshots: int = 5) -> Path:
    """A run folder small enough to commit: everything :func:`train` needs to go on, less the replay buffer.

    ``to`` gets the checkpoint without its transitions (networks, optimisers, counters, RNG states: a few MB
    where the buffer grows to hundreds), ``config.json``, ``eval.csv``, ``medium.json`` if any, and
    ``snapshots`` of the snapshots spread over the run (always the first and the last). ``train(cfg, to,
    resume=True)`` continues it on another machine with an empty buffer, which the policy then refills.

    Returns:
        the folder ``to`` (an older one is replaced only once the new one is complete).
    """
    run, dest = Path(run), Path(to)
    if not (run / "checkpoint.pt").is_file():
        raise FileNotFoundError(f"{run} holds no SAC checkpoint (checkpoint.pt) to pack")
    if snapshots < 1:
        raise ValueError(f"snapshots must be >= 1, got {snapshots}")
    state = safe_load(run / "checkpoint.pt")
    state["buffer"] = None
    rows = [r for r in read_eval_log(run) if (run / "snapshots" / r["snapshot"]).is_file()]
    staging = dest.with_name(f".{dest.name}.staging")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "snapshots").mkdir(parents=True)
    atomic_save(state, staging / "checkpoint.pt")
    for name in ("config.json", "eval.csv", "medium.json"):
        if (run / name).is_file():
            shutil.copy2(run / name, staging / name)
    for i in _spread(len(rows), snapshots):
        shutil.copy2(run / "snapshots" / rows[i]["snapshot"], staging / "snapshots" / rows[i]["snapshot"])
    return replace_dir(staging, dest)


# ------------------------------------------------------------------------------------------ CLI
def _parse_train(argv):
    d = SACConfig()
    p = argparse.ArgumentParser(prog="python -m torchrl_lpt.generators.sac",
                                description="Train a SAC behaviour policy (D4RL's recipe), snapshot it at every "
                                            "evaluation, stop at medium. `... sac export RUN` ships the snapshots.")
    p.add_argument("--env", default=d.env_id, help="gymnasium env id (default %(default)s)")
    p.add_argument("--out", required=True, help="run folder: checkpoint.pt, eval.csv, snapshots/, medium.json")
    p.add_argument("--resume", action="store_true", help="continue the run in --out if there is one (else start it)")
    p.add_argument("--steps", type=int, default=d.total_steps, help="env-step budget (default %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--init-random-steps", type=int, default=d.init_random_steps)
    p.add_argument("--eval-every", type=int, default=d.eval_every)
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes)
    p.add_argument("--frames-per-batch", type=int, default=d.frames_per_batch)
    p.add_argument("--medium-return", type=float, default=None,
                   help="eval return defining medium (default: 1/3 of D4RL's expert reference of the env)")
    p.add_argument("--no-stop-at-medium", action="store_true", help="keep training after medium")
    p.add_argument("--checkpoint-minutes", type=float, default=d.checkpoint_minutes)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    cfg = SACConfig(env_id=a.env, total_steps=a.steps, seed=a.seed, init_random_steps=a.init_random_steps,
                    eval_every=a.eval_every, eval_episodes=a.eval_episodes, frames_per_batch=a.frames_per_batch,
                    medium_return=a.medium_return, stop_at_medium=not a.no_stop_at_medium,
                    checkpoint_minutes=a.checkpoint_minutes)
    return cfg, a


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "pack":
        p = argparse.ArgumentParser(prog="python -m torchrl_lpt.generators.sac pack",
                                    description="copy a run without its replay buffer (to commit it; --resume "
                                                "continues it elsewhere)")
        p.add_argument("run")
        p.add_argument("to")
        p.add_argument("--snapshots", type=int, default=5, help="snapshots to keep, spread over the run")
        a = p.parse_args(argv[1:])
        try:
            dest = pack(a.run, a.to, snapshots=a.snapshots)
        except (FileNotFoundError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        size = sum(f.stat().st_size for f in dest.rglob("*") if f.is_file()) / 1e6
        print(f"{dest}: {size:.1f} MB; continue it with --out {dest} --resume (or copy it first)")
        return 0
    if argv and argv[0] == "export":
        p = argparse.ArgumentParser(prog="python -m torchrl_lpt.generators.sac export",
                                    description="copy a run's snapshots up to medium into the package")
        p.add_argument("run")
        p.add_argument("--to", default=None, help="destination (default torchrl_lpt/generators/policies/<env>)")
        p.add_argument("--medium", default=None, help="snapshot to ship as medium (default: the run's medium.json)")
        p.add_argument("--max-snapshots", type=int, default=25)
        a = p.parse_args(argv[1:])
        try:
            dest = export(a.run, a.to, medium=a.medium, max_snapshots=a.max_snapshots)
        except (FileNotFoundError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        index = json.loads((dest / "index.json").read_text())
        size = sum(f.stat().st_size for f in dest.iterdir()) / 1e6
        print(f"{dest}: {len(index['snapshots'])} snapshots ({size:.1f} MB), medium {index['medium']} "
              f"(eval {index['medium_eval_return']:.1f} at {index['medium_env_steps']:,} steps)")
        return 0
    cfg, a = _parse_train(argv)
    torch.set_num_threads(a.threads)
    try:
        cfg.validate()
        train(cfg, a.out, resume=a.resume, progress=not a.no_progress, log=lambda m: print(m, flush=True))
    except (ValueError, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
