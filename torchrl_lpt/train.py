"""Training LPT on a :class:`~torchrl_lpt.data.TrajectoryDataset` (Algorithm 1), with checkpoints.

* :func:`train` -- AdamW, linear warm-up (then linear decay, as the official HF
  Trainer), global gradient-norm clipping (0.25, the official ``max_grad_norm``),
  persistent chains written back into the replay buffer, a periodic evaluation
  callback, atomic checkpoints and ``resume``.

The parts it trains come from :mod:`torchrl_lpt.factory` (``build_loss``, ``make_optimizer``,
``make_actor``, ...), its checkpoints go through :mod:`torchrl_lpt.checkpoint`; both are re-exported
here, where they used to live.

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
from torch import nn

from .chains import chain_columns, set_chain_columns, write_back_chains
from .checkpoint import (atomic_save, check_architecture, check_spec, load_checkpoint, read_checkpoint,  # noqa: F401
                         save_checkpoint)
from .config import LPTConfig
from .distributed import setup as setup_distributed
from .factory import (best_chain, build_loss, dataset_spec, make_actor, make_optimizer,  # noqa: F401
                      make_scheduler, resolve_target)
from .objectives import LPTLoss

__all__ = [
    "TrainResult",
    "train",
    # re-exported from torchrl_lpt.factory and torchrl_lpt.checkpoint (their old home)
    "dataset_spec",
    "build_loss",
    "make_optimizer",
    "make_scheduler",
    "make_actor",
    "best_chain",
    "resolve_target",
    "atomic_save",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint",
    "check_spec",
]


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
        return chain_columns(self.replay_buffer)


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
        check_architecture(state.get("config", {}), cfg, where=f"checkpoint {ckpt_path}")
        loss.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        set_chain_columns(rb, state["chains"])  # every rank: all rows (it samples its own)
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
        return chain_columns(rb) if ddp is None else ddp.gather_chains(chain_columns(rb))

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
            set_chain_columns(rb, columns)
    loss.eval().cpu()
    return TrainResult(loss=loss, replay_buffer=rb, cfg=cfg, spec=spec, step=total, history=history,
                       checkpoint=ckpt_path, wall_time=time.perf_counter() - t0)
