"""Training LPT on a :class:`~torchrl_lpt.data.TrajectoryDataset` (Algorithm 1), with checkpoints.

* :func:`build_loss` -- prior, trajectory generator and return head from a dataset's
  spec + an :class:`~torchrl_lpt.config.LPTConfig`, wrapped in :class:`~torchrl_lpt.LPTLoss`
  (the loss owns the three modules, so ``loss.state_dict()`` is the model).
* :func:`train` -- AdamW, linear warm-up (then linear decay, as the official HF
  Trainer), global gradient-norm clipping (0.25, the official ``max_grad_norm``),
  persistent chains written back into the replay buffer, a periodic evaluation
  callback, atomic checkpoints and ``resume``.
* :func:`make_actor` / :func:`load_checkpoint` -- an :class:`~torchrl_lpt.actor.LPTActor`
  from a trained loss module or a checkpoint file.

A checkpoint (``torch.save`` of a dict, written to ``PATH.tmp``, flushed to disk, then
``os.replace``-d onto ``PATH``, so a process killed mid-write leaves the previous one intact) holds
``model`` (the loss state dict), ``optimizer``, ``scheduler``, ``step``, ``chains``
(the buffer's ``z0_chain`` ``[n_traj, *latent_shape]`` and ``z0_chain_valid`` ``[n_traj]``),
``spec`` (observation / action spec of the data), ``config`` and the RNG state.

Data-parallel (``torchrun --nproc_per_node N``): :func:`train` shards the trajectories over
the ranks and all-reduces the gradients (:mod:`torchrl_lpt.distributed`); the checkpoint
is the same file, its chains gathered from every rank, plus ``extra["world_size"]`` and
``extra["rng_ranks"]``. See docs/scaling.md.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDict
from torch import nn

from .actor import LPTActor
from .chains import write_back_chains
from .config import LPTConfig
from .distributed import setup as setup_distributed
from .modules import make_prior, make_return_head, make_trajectory_generator
from .objectives import LPTLoss

__all__ = [
    "dataset_spec",
    "build_loss",
    "make_optimizer",
    "make_scheduler",
    "make_actor",
    "best_chain",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint",
    "check_spec",
    "resolve_target",
    "TrainResult",
    "train",
]

CHECKPOINT_VERSION = 1
# What load_checkpoint needs, and what resuming needs on top.
_MODEL_KEYS = ("model", "spec", "config", "step")
_RESUME_KEYS = ("optimizer", "scheduler", "chains", "rng")
# LPTConfig fields that shape the parameters: a resumed run must keep them.
MODEL_FIELDS = ("n_layers", "n_heads", "hidden", "context_length", "latent_tokens", "latent_dim", "prior",
                "unet_dim", "unet_dim_mults", "return_hidden", "max_timestep")


def _norm(v):
    return tuple(v) if isinstance(v, (list, tuple)) else v


# ----------------------------------------------------------------------------- model
def dataset_spec(dataset) -> dict:
    """What a model trained on ``dataset`` needs from it: sizes, normalisation, source."""
    return {
        "obs_dim": int(dataset.obs_dim),
        "action_dim": int(dataset.action_dim),
        "discrete": bool(dataset.discrete),
        "n_traj": len(dataset),
        "max_length": int(dataset.max_length),
        "source": str(dataset.metadata.get("source", "?")),
        "return_loc": float(dataset.return_loc),
        "return_scale": float(dataset.return_scale),
        "return_max": float(dataset.returns.max()),
        "obs_loc": dataset.obs_loc.clone(),
        "obs_scale": dataset.obs_scale.clone(),
    }


def build_loss(spec: dict, cfg: LPTConfig) -> LPTLoss:
    """Prior ``U_alpha``, generator ``p_beta`` and return head ``p_gamma`` for ``spec``, inside an ``LPTLoss``.

    Args:
        spec: :func:`dataset_spec` of the training data (or a checkpoint's ``spec``).
        cfg: the run's config.
    """
    latent = cfg.latent_shape
    prior_kw = dict(dim=cfg.unet_dim, dim_mults=tuple(cfg.unet_dim_mults)) if cfg.prior == "unet" else {}
    prior = make_prior(latent, cfg.prior, **prior_kw)
    bound = None if (spec["discrete"] or cfg.action_bound is None) else float(cfg.action_bound)
    gen = make_trajectory_generator(
        spec["obs_dim"], spec["action_dim"], latent_shape=latent, context_length=cfg.context_length,
        hidden=cfg.hidden, n_layers=cfg.n_layers, n_heads=cfg.n_heads, discrete=spec["discrete"],
        action_low=None if bound is None else -bound, action_high=bound, max_timestep=cfg.max_timestep,
        obs_loc=spec["obs_loc"], obs_scale=spec["obs_scale"], dropout=cfg.dropout, action_std=cfg.action_std,
        latent_init=cfg.latent_init, action_token_dropout=cfg.action_token_dropout, attention=cfg.attention,
    )
    scale = cfg.return_scale if cfg.return_scale is not None else spec["return_scale"]
    head = make_return_head(latent, hidden=cfg.return_hidden, sigma=cfg.return_sigma,
                            return_loc=spec["return_loc"], return_scale=scale)
    return LPTLoss(prior, gen, head, langevin_steps=cfg.langevin_steps,
                   langevin_steps_persistent=cfg.langevin_steps_persistent,
                   langevin_step_size=cfg.langevin_step_size, langevin_grad_clip=cfg.langevin_grad_clip,
                   return_weight=cfg.return_weight)


def make_optimizer(loss: nn.Module, cfg: LPTConfig) -> torch.optim.Optimizer:
    """AdamW over the three modules (official: ``adamw_torch``, weight decay 1e-4)."""
    return torch.optim.AdamW(loss.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def make_scheduler(optimizer, cfg: LPTConfig, total_steps: int | None = None):
    """Linear warm-up over ``warmup_ratio * total_steps``, then linear decay to 0 (or constant)."""
    total = max(int(total_steps if total_steps is not None else cfg.train_steps), 1)
    warmup = int(cfg.warmup_ratio * total)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        if cfg.lr_decay == "constant":
            return 1.0
        return max(0.0, (total - step) / max(total - warmup, 1))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def resolve_target(target, cfg: LPTConfig, spec: dict, ref_scores=None) -> float:
    """The planning target ``y`` in data units.

    Args:
        target: a number; ``None`` (the dataset's max return, ``"data_max"``: a return the data
            reached keeps the plan on the posteriors' manifold); or one of ``"env_target"`` (the
            preset's official target), ``"data_max"``, ``"ref_max"``.
    """
    if target is None:
        target = "data_max"
    if isinstance(target, str):
        if target == "env_target":
            if cfg.env_target is None:
                raise ValueError(f"target 'env_target': preset {cfg.name!r} has no env_target")
            target = cfg.env_target
        elif target == "data_max":
            target = spec["return_max"]
        elif target == "ref_max":
            if ref_scores is None:
                raise ValueError("target 'ref_max': the dataset carries no reference scores")
            target = ref_scores[1]
        else:
            try:
                target = float(target)
            except ValueError:
                raise ValueError(f"target return {target!r} is not a number nor one of "
                                 "'env_target', 'data_max', 'ref_max'") from None
    target = float(target)
    if not math.isfinite(target):
        raise ValueError(f"target return must be finite, got {target!r}")
    return target


def best_chain(chains: dict, returns: torch.Tensor) -> torch.Tensor | None:
    """The stored chain ``[*latent_shape]`` of the highest-return trajectory that has one (official plan init)."""
    valid = chains["z0_chain_valid"].bool()
    if not valid.any():
        return None
    masked = torch.where(valid, returns.float(), torch.full_like(returns.float(), -float("inf")))
    return chains["z0_chain"][int(masked.argmax())].clone()


def make_actor(loss: LPTLoss, cfg: LPTConfig, *, target_return: float, guidance_weight: float | None = None,
               init_chain: torch.Tensor | None = None, plan_init: str | None = None) -> LPTActor:
    """An eval-mode :class:`LPTActor` sharing the loss module's prior, generator and return head.

    ``plan_init="chain"`` without an ``init_chain`` falls back to noise.
    """
    plan_init = plan_init or cfg.plan_init
    if plan_init == "chain" and init_chain is None:
        plan_init = "noise"
    actor = LPTActor(
        loss.prior, loss.trajectory_generator, loss.return_head, target_return=target_return,
        guidance_weight=cfg.guidance_weight if guidance_weight is None else guidance_weight,
        langevin_steps=cfg.plan_langevin_steps, langevin_step_size=cfg.plan_step_size,
        plan_init=plan_init, init_chain=init_chain if plan_init == "chain" else None,
    )
    return actor.eval()


# ------------------------------------------------------------------------ checkpoints
def _all_rows(rb) -> torch.Tensor:
    return torch.arange(len(rb.storage))  # one row per trajectory (TrajectoryDataset.replay_buffer)


def _chain_columns(rb) -> dict:
    rows = rb.storage.get(_all_rows(rb)).select("z0_chain", "z0_chain_valid")
    return {"z0_chain": rows["z0_chain"].clone(), "z0_chain_valid": rows["z0_chain_valid"].clone()}


def _set_chain_columns(rb, chains: dict) -> None:
    index = _all_rows(rb)
    expected = rb.storage.get(index[:1])["z0_chain"].shape[1:]
    if tuple(chains["z0_chain"].shape) != (len(index), *expected):
        raise ValueError(f"checkpoint chains have shape {tuple(chains['z0_chain'].shape)}, the replay buffer "
                         f"expects {(len(index), *expected)} (n_traj, *latent_shape)")
    rb.storage.set(index, TensorDict({"z0_chain": chains["z0_chain"], "z0_chain_valid": chains["z0_chain_valid"]},
                                     batch_size=[len(index)]))


def save_checkpoint(path, *, loss, optimizer, scheduler, step: int, chains: dict, spec: dict, cfg: LPTConfig,
                    extra: dict | None = None) -> Path:
    """Write a checkpoint atomically: ``PATH.tmp`` first, then ``os.replace`` onto ``PATH``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "version": CHECKPOINT_VERSION,
        "model": loss.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "step": int(step),
        "chains": chains,
        "spec": spec,
        "config": cfg.to_dict(),
        "rng": torch.get_rng_state(),
        "extra": extra or {},
    }
    return atomic_save(state, path)


def atomic_save(obj, path) -> Path:
    """``torch.save`` to ``PATH.tmp``, flush it to disk, then ``os.replace`` it onto ``PATH``.

    A process killed at any point (even ``kill -9``) leaves either the previous ``PATH``
    or the new one, never half a file; a stale ``PATH.tmp`` is overwritten by the next save.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())  # the rename must not reach the disk before the data (power loss)
    os.replace(tmp, path)
    if hasattr(os, "O_DIRECTORY"):  # POSIX: make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return path


def read_checkpoint(path, *, resume: bool = False) -> dict:
    """The raw state of a checkpoint file, checked: ``ValueError`` naming the file if it is cut
    short, not a torch file, or not a torchrl_lpt checkpoint (``resume``: one that can be continued)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a cut zip archive, a pickle of something else, ...: torch raises many kinds
        reason = str(err).strip().splitlines()[0].split(". ")[0] if str(err).strip() else type(err).__name__
        raise ValueError(
            f"checkpoint {path} cannot be read ({reason}): the file is truncated or not a torch checkpoint "
            f"({path.stat().st_size} bytes). Our own writes never leave a cut file (they go through "
            f"{path.name}.tmp), so it was copied or replaced partially; delete it to start over."
        ) from None
    needed = _MODEL_KEYS + (_RESUME_KEYS if resume else ())
    missing = [k for k in needed if not isinstance(state, dict) or state.get(k) is None]
    if missing:
        what = f"a dict with keys {sorted(state)}" if isinstance(state, dict) else f"a {type(state).__name__}"
        raise ValueError(f"{path} is not a torchrl_lpt {'training ' if resume else ''}checkpoint: it lacks "
                         f"{missing} (it holds {what}); expected the output of save_checkpoint / train()")
    if state.get("version", CHECKPOINT_VERSION) > CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint {path} has format version {state['version']}; this torchrl_lpt reads "
                         f"version {CHECKPOINT_VERSION} and older")
    return state


def check_spec(saved: dict, current: dict, where: str = "checkpoint") -> None:
    """Raise ``ValueError`` if the data ``current`` does not match the data a checkpoint was trained on."""
    diffs = [f"{k}: {where} has {saved.get(k)!r}, the dataset has {current.get(k)!r}"
             for k in ("obs_dim", "action_dim", "discrete", "n_traj") if saved.get(k) != current.get(k)]
    if diffs:
        raise ValueError(f"{where} was trained on data with another observation/action spec "
                         f"(trained on {saved.get('source')!r}, given {current.get('source')!r}): "
                         + "; ".join(diffs))


def load_checkpoint(path, spec: dict | None = None) -> tuple[LPTLoss, LPTConfig, dict]:
    """Rebuild the model of a checkpoint. Returns ``(loss_module, config, raw_state)``.

    Args:
        spec: when given (:func:`dataset_spec` of the data at hand), it must match the checkpoint's.
    """
    path = Path(path)
    state = read_checkpoint(path)
    if spec is not None:
        check_spec(state["spec"], spec, where=f"checkpoint {path}")
    cfg = LPTConfig.from_dict(state["config"])
    loss = build_loss(state["spec"], cfg)
    loss.load_state_dict(state["model"])
    return loss, cfg, state


# ------------------------------------------------------------------------------ train
class _StopOnInterrupt:
    """Ctrl-C (SIGINT) during training: the first one lets the current step finish, then
    :func:`train` saves a checkpoint and raises ``KeyboardInterrupt``; a second one
    interrupts at once. Installed only in the main thread, over Python's default handler."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\ninterrupted: saving a checkpoint after this step (Ctrl-C again to stop at once, unsaved)",
              file=sys.stderr)

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


@dataclass
class TrainResult:
    """What :func:`train` hands back."""

    loss: LPTLoss
    replay_buffer: object
    cfg: LPTConfig
    spec: dict
    step: int
    history: list = field(default_factory=list)  # one dict per logged / evaluated step
    checkpoint: Path | None = None
    wall_time: float = 0.0

    def chains(self) -> dict:
        return _chain_columns(self.replay_buffer)


def _log(logger, metrics: dict, step: int) -> None:
    if logger is None:
        return
    for k, v in metrics.items():
        if isinstance(v, (int, float)) and math.isfinite(float(v)):
            logger.log_scalar(k, float(v), step=step)


def train(
    dataset,
    cfg: LPTConfig,
    *,
    steps: int | None = None,
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    checkpoint_every: int | None = None,
    eval_fn: Callable[[int, LPTLoss, dict], dict] | None = None,
    eval_every: int | None = None,
    logger=None,
    log_every: int = 50,
    progress: bool = True,
    device: str | torch.device | None = None,
    data_parallel: bool | None = None,
    bf16: bool = False,
) -> TrainResult:
    """Train LPT on ``dataset`` with ``cfg`` (Algorithm 1).

    Args:
        dataset: a :class:`~torchrl_lpt.data.TrajectoryDataset`.
        cfg: an :class:`~torchrl_lpt.config.LPTConfig`.

    Keyword Args:
        steps: total gradient steps (default ``cfg.train_steps``); the LR schedule spans them.
        seed: seeds torch (init, sampling, Langevin noise).
        checkpoint: path of the checkpoint file, written every ``checkpoint_every`` steps
            and at the end.
        resume: continue from ``checkpoint`` if it exists (model, optimizer, scheduler,
            chains, step, RNG); its spec must match ``dataset``'s. A truncated or foreign
            file is a ``ValueError`` naming it (:func:`read_checkpoint`).
        eval_fn: ``(step, loss_module, chains) -> dict`` of metrics, called every
            ``eval_every`` steps and at the end (modules are put back in train mode after).
        logger: a TorchRL ``Logger`` (e.g. ``CSVLogger``); metrics go through ``log_scalar``.
        log_every: steps between training-metric logs.
        progress: tqdm bar.
        device: where the model trains (e.g. ``"cuda"``); the replay buffer and its chains stay on
            the CPU, batches are moved over, and ``eval_fn`` and the returned model run on the CPU
            (the envs do). Default: the CPU. Data-parallel on CUDA: ``"cuda"`` is ``cuda:LOCAL_RANK``.
        data_parallel: train as one rank of a data-parallel run (:mod:`torchrl_lpt.distributed`):
            each rank samples ``cfg.batch_size / world_size`` trajectories of its own shard, the
            gradients are all-reduced, rank 0 alone logs, evaluates and writes the checkpoint
            (with every rank's chains). Default ``None``: when launched with several ranks
            (``torchrun``, which this joins: gloo on the CPU, nccl on CUDA) or inside an
            initialised process group of several; ``False`` trains alone in any case.
        bf16: run the loss (Langevin posterior and MLE pass) under ``torch.autocast`` in bfloat16
            on ``device``; the parameters, optimizer and chains stay float32.

    Ctrl-C: the step in progress finishes, the checkpoint is saved at it and
    ``KeyboardInterrupt`` is raised; ``resume=True`` then continues as if never stopped
    (data-parallel: every rank stops after the same step; a resume with another number of
    ranks keeps the model, optimizer and chains, and re-seeds the ranks' random streams).

    Returns:
        a :class:`TrainResult`.

    Raises:
        ValueError: the dataset's returns are all equal (:meth:`~torchrl_lpt.data.TrajectoryDataset.check_trainable`),
            or the checkpoint to resume does not fit (another spec or architecture, truncated, foreign).
    """
    from tqdm.auto import tqdm

    total = int(cfg.train_steps if steps is None else steps)
    if total < 0:
        raise ValueError(f"steps must be >= 0, got {total}")
    dataset.check_trainable()
    spec = dataset_spec(dataset)
    ddp = setup_distributed(device) if data_parallel is not False else None
    if data_parallel and ddp is None:
        raise ValueError("data_parallel=True but this process is alone: launch it with torchrun --nproc_per_node N "
                         "or initialise a torch.distributed process group of several ranks")
    main = ddp is None or ddp.is_main
    batch_size, sampler = cfg.batch_size, cfg.sampler
    if ddp is not None:  # everything checked before any work, on every rank
        batch_size = ddp.local_batch_size(cfg.batch_size)
        sampler = ddp.sampler(dataset, cfg.sampler)
        device = ddp.device(device)
        logger = logger if main else None
        progress = progress and main
    torch.manual_seed(seed)
    loss = build_loss(spec, cfg).to(device or "cpu")
    if ddp is not None:
        ddp.broadcast_module(loss)
        ddp.seed(seed)
    rb = dataset.replay_buffer(batch_size, sampler=sampler, latent_shape=cfg.latent_shape)
    optimizer = make_optimizer(loss, cfg)
    scheduler = make_scheduler(optimizer, cfg, total)
    start, history = 0, []
    ckpt_path = Path(checkpoint) if checkpoint is not None else None
    state = None
    if resume and ckpt_path is not None:
        def read():
            return read_checkpoint(ckpt_path, resume=True) if ckpt_path.is_file() else None

        # rank 0 reads the file (other nodes need not see it) and hands it, or its error, to all
        state = read() if ddp is None else ddp.broadcast_from_main(read)
    if state is not None:
        check_spec(state["spec"], spec, where=f"checkpoint {ckpt_path}")
        saved_cfg = state.get("config", {})
        arch = [f"{k}: checkpoint {saved_cfg.get(k)!r}, config {getattr(cfg, k)!r}" for k in MODEL_FIELDS
                if k in saved_cfg and _norm(saved_cfg[k]) != _norm(getattr(cfg, k))]
        if arch:
            raise ValueError(f"checkpoint {ckpt_path} has another model architecture than the config: "
                             + "; ".join(arch))
        loss.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        _set_chain_columns(rb, state["chains"])  # every rank: all rows (it samples its own)
        start = int(state["step"])  # the LR schedule now spans `steps` (it may differ from the first run's)
        history = list(state.get("extra", {}).get("history", []))
        rng_ranks = state.get("extra", {}).get("rng_ranks")
        if ddp is None or (rng_ranks is not None and len(rng_ranks) == ddp.world_size):
            torch.set_rng_state(state["rng"] if ddp is None else rng_ranks[ddp.rank])
        else:  # another number of ranks than the run saved: fresh streams, continued from the step
            torch.manual_seed(seed + start)
            ddp.seed(seed + start)
        if progress:
            print(f"resumed from {ckpt_path} at step {start}")

    def chains():
        """The chain columns with every rank's rows (on rank 0; ``None`` on the others). Collective."""
        return _chain_columns(rb) if ddp is None else ddp.gather_chains(_chain_columns(rb))

    def save(step):
        if ckpt_path is None:
            return
        columns, extra = chains(), {"history": history}
        if ddp is not None:  # collective: every rank takes part, rank 0 writes
            extra.update(rng_ranks=ddp.gather_rng(), world_size=ddp.world_size)
            if not main:
                return
        save_checkpoint(ckpt_path, loss=loss, optimizer=optimizer, scheduler=scheduler, step=step,
                        chains=columns, spec=spec, cfg=cfg, extra=extra)

    def evaluate(step):
        columns = chains()  # collective under data parallelism: all ranks are at this step
        if not main:
            return {}
        loss.eval().cpu()
        try:
            metrics = dict(eval_fn(step, loss, columns) or {})
        finally:
            loss.train().to(device or "cpu")  # in place: the optimizer keeps its parameters
        history.append({"step": step, **metrics})
        _log(logger, metrics, step)
        return metrics

    t0 = time.perf_counter()
    loss.train()
    bar = tqdm(range(start, total), initial=start, total=total, desc=f"LPT {cfg.name}", disable=not progress,
               smoothing=0.05)
    running, n_running, last_eval, done, interrupted = {}, 0, None, start, False
    amp_device = torch.device(device or "cpu").type
    with _StopOnInterrupt() as stop:
        for step in bar:
            sample = rb.sample()
            with torch.autocast(amp_device, dtype=torch.bfloat16, enabled=bf16):
                out = loss(sample if device is None else sample.to(device))
            objective = out["loss_action"] + out["loss_return"]
            if ddp is not None:  # the ranks agree on the global batch, an interrupt, a non-finite loss
                # a Ctrl-C counts from the step whose all-reduce saw it, on every rank at once
                objective, interrupted, ddp_metrics = ddp.objective(loss, out, sample, stop.requested)
                if ddp_metrics is None:
                    raise FloatingPointError(f"step {step}: non-finite loss on a rank; lower lr or "
                                             "langevin_step_size")
            if not torch.isfinite(objective):
                raise FloatingPointError(f"step {step}: non-finite loss (loss_action={out['loss_action'].item()}, "
                                         f"loss_return={out['loss_return'].item()}); lower lr or langevin_step_size")
            optimizer.zero_grad(set_to_none=True)
            objective.backward()
            if ddp is not None:
                ddp.all_reduce_gradients(loss.parameters())
            grad_norm = nn.utils.clip_grad_norm_(loss.parameters(), cfg.grad_clip) if cfg.grad_clip else None
            optimizer.step()
            scheduler.step()
            write_back_chains(rb, sample, out["z0"].cpu())

            metrics = ddp_metrics if ddp is not None else {
                k: out[k].item() for k in ("loss_action", "loss_return", "energy_before", "energy_after",
                                           "return_error")}
            metrics["lr"] = scheduler.get_last_lr()[0]
            if grad_norm is not None:
                metrics["grad_norm"] = float(grad_norm)
            for k, v in metrics.items():
                running[k] = running.get(k, 0.0) + v
            n_running += 1
            done = step + 1
            if done % log_every == 0 or done == total:
                avg = {f"train/{k}": v / n_running for k, v in running.items()}
                running, n_running = {}, 0
                _log(logger, avg, done)
                history.append({"step": done, **avg})
                bar.set_postfix(act=f"{avg['train/loss_action']:.3f}", ret=f"{avg['train/loss_return']:.3f}",
                                rerr=f"{avg['train/return_error']:.2f}")
            if eval_fn is not None and eval_every and done % eval_every == 0 and done != total:
                metrics = evaluate(done)
                last_eval = done
                if main:
                    bar.write(f"step {done}: " + ", ".join(f"{k}={v:.3g}" for k, v in metrics.items()
                                                           if isinstance(v, (int, float))))
            if checkpoint_every and done % checkpoint_every == 0 and done != total:
                save(done)
            if (stop.requested if ddp is None else interrupted):
                break
    bar.close()
    if (stop.requested if ddp is None else interrupted):  # a whole step was taken: the checkpoint resumes there
        save(done)
        raise KeyboardInterrupt(f"training interrupted after step {done} of {total}"
                                + (f"; checkpoint saved to {ckpt_path}" if ckpt_path else " (no checkpoint path)"))
    if eval_fn is not None and last_eval != total:
        evaluate(total)
    save(total)
    if ddp is not None:  # the returned buffer of rank 0 holds every rank's chains (TrainResult.chains)
        columns = chains()
        if main:
            _set_chain_columns(rb, columns)
    loss.eval().cpu()
    return TrainResult(loss=loss, replay_buffer=rb, cfg=cfg, spec=spec, step=total, history=history,
                       checkpoint=ckpt_path, wall_time=time.perf_counter() - t0)
