"""Training LPT on a :class:`~torchrl_lpt.data.TrajectoryDataset` (Algorithm 1), with checkpoints.

* :class:`TrainingRun` -- Algorithm 1's loop in parts a script calls (``posterior``, ``mle_step``,
  ``write_back_chains``), with resume, Ctrl-C / SIGTERM, logging, evaluation and checkpoints around the steps.
* :func:`train` -- that loop, in one call: AdamW, linear warm-up (then linear decay, as the official HF
  Trainer), global gradient-norm clipping (0.25, the official ``max_grad_norm``),
  persistent chains written back into the replay buffer, a periodic evaluation
  callback, atomic checkpoints and ``resume``.

The parts it trains come from :mod:`torchrl_lpt.factory` (``build_loss``, ``make_optimizer``, ...), its
checkpoints go through :mod:`torchrl_lpt.checkpoint`.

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

from .chains import chain_columns, set_chain_columns
from .checkpoint import check_architecture, check_spec, read_checkpoint, save_checkpoint
from .config import LPTConfig
from .distributed import STEP_METRICS
from .distributed import setup as setup_distributed
from .factory import build_loss, dataset_spec, make_optimizer, make_scheduler
from .objectives import LPTLoss

__all__ = [
    "TrainResult",
    "TrainingInterrupted",
    "TrainingRun",
    "raise_on_sigterm",
    "train",
]


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped by a signal: ``signum`` is ``signal.SIGINT`` (Ctrl-C) or ``signal.SIGTERM`` (``kill PID``,
    a scheduler's stop). A ``KeyboardInterrupt``, so that code written for Ctrl-C handles both; a command line
    exits with ``128 + signum`` (130, 143), as a shell reports a process the signal killed."""

    def __init__(self, message: str = "", signum: int = signal.SIGINT):
        super().__init__(message)
        self.signum = int(signum)


def raise_on_sigterm(signum, frame):
    """A SIGTERM handler that raises :class:`TrainingInterrupted` (outside training: a script's clean-up runs,
    then it exits 143). :class:`TrainingRun` replaces it while it trains, as it replaces Python's default."""
    raise TrainingInterrupted("terminated (SIGTERM)", signum)


class _StopOnInterrupt:
    """Ctrl-C (SIGINT) or SIGTERM during training: the first one lets the current step finish, then
    :class:`TrainingRun` saves a checkpoint and raises :class:`TrainingInterrupted`; a second one
    stops at once, unsaved. Installed only in the main thread, and only over the default handlers
    (Python's ``default_int_handler``, ``SIG_DFL`` or :func:`raise_on_sigterm` for SIGTERM): a job started
    with ``&`` from a script has SIGINT ignored, and it stays ignored (``kill PID`` sends SIGTERM)."""

    def __init__(self):
        self.requested = False
        self.signum = None
        self._previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for signum, defaults in ((signal.SIGINT, (signal.default_int_handler,)),
                                     (signal.SIGTERM, (signal.SIG_DFL, raise_on_sigterm))):
                if signal.getsignal(signum) in defaults:
                    self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise TrainingInterrupted("stopped at once, no checkpoint of this step", signum)
        self.requested, self.signum = True, signum
        how = "Ctrl-C" if signum == signal.SIGINT else "kill"
        print(f"\n{signal.Signals(signum).name}: saving a checkpoint after this step ({how} again to stop at "
              "once, unsaved)", file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous = {}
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
    wall_time: float = 0.0  # seconds of training, summed over resumed runs (TrainingRun.train_time)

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
    log_every: int = 10,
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

    Ctrl-C or SIGTERM (``kill PID``): the step in progress finishes, the checkpoint is saved at it and
    :class:`TrainingInterrupted` (a ``KeyboardInterrupt``, with the signal's ``signum``) is raised; ``resume=True`` then continues as if never stopped
    (data-parallel: every rank stops after the same step; a resume with another number of
    ranks keeps the model, optimizer and chains, and re-seeds the ranks' random streams).

    Returns:
        a :class:`TrainResult`.

    Raises:
        ValueError: the dataset's returns are all equal (:meth:`~torchrl_lpt.data.TrajectoryDataset.check_trainable`),
            or the checkpoint to resume does not fit (another spec or architecture, truncated, foreign).
    """
    run = TrainingRun(dataset, cfg, steps=steps, seed=seed, checkpoint=checkpoint, resume=resume,
                      checkpoint_every=checkpoint_every, eval_fn=eval_fn, eval_every=eval_every, logger=logger,
                      log_every=log_every, progress=progress, device=device, data_parallel=data_parallel, bf16=bf16)
    for _ in run:  # from the checkpoint's step when resuming; Ctrl-C: stops after a whole step, saved
        sample = run.replay_buffer.sample()
        out = run.posterior(sample)  # Langevin on log p(z0 | tau, y), then the loss terms at the sampled z0
        run.mle_step(out, sample)  # one gradient step on alpha, beta, gamma (all-reduced under data parallel)
        run.write_back_chains(sample, out)  # the persistent chains: each trajectory's z0 for its next visit
    return run.finish()


class TrainingRun:
    """Algorithm 1's loop, in parts a script can call (``examples/lpt_d4rl.py`` does; :func:`train` too)::

        run = TrainingRun(dataset, cfg, steps=..., checkpoint=..., resume=True)
        for step in run:                            # resume, Ctrl-C, logging, evaluation, checkpoints
            sample = run.replay_buffer.sample()
            out = run.posterior(sample)             # Langevin posterior z0 ~ p(z0 | tau, y) + loss terms
            run.mle_step(out, sample)               # MLE step on alpha, beta, gamma
            run.write_back_chains(sample, out)      # persistent chains
        result = run.finish()                       # final evaluation and checkpoint -> TrainResult

    Building it sets up everything before the first step: the model (:func:`~torchrl_lpt.factory.build_loss`),
    AdamW and the schedule, the replay buffer with its chain columns, data parallelism when launched so
    (:mod:`torchrl_lpt.distributed`) and the state of the checkpoint to resume. The arguments are those of
    :func:`train`. Iterating yields the step numbers ``start, ..., total - 1``; after each step's body it
    logs, evaluates and checkpoints on schedule, and stops after the step a Ctrl-C or SIGTERM came in (the
    checkpoint saved, then ``KeyboardInterrupt``).

    Attributes:
        loss: the :class:`~torchrl_lpt.LPTLoss` (it owns prior, generator and return head), on ``device``.
        replay_buffer: the trajectories (this rank's shard under data parallelism) with their chains.
        optimizer, scheduler: AdamW and its LR schedule.
        start, total: the first step to take (a resumed checkpoint's) and the number of steps in all.
        history: the logged and evaluated metrics so far (one dict per step that has any).
    """

    def __init__(self, dataset, cfg: LPTConfig, *, steps=None, seed=0, checkpoint=None, resume=False,
                 checkpoint_every=None, eval_fn=None, eval_every=None, logger=None, log_every=10, progress=True,
                 device=None, data_parallel=None, bf16=False):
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
        # the energy at the sampled z0 is a diagnostic that costs a forward per step: not evaluated here
        loss.select_out_keys(*(k for k in loss.out_keys if k != "energy_after"))
        if ddp is not None:
            ddp.broadcast_module(loss)
            ddp.seed(seed)
        self.cfg, self.spec, self.ddp, self.main, self.device, self.bf16 = cfg, spec, ddp, main, device, bf16
        self.loss, self.total, self.seed = loss, total, seed
        self.replay_buffer = dataset.replay_buffer(batch_size, sampler=sampler, latent_shape=cfg.latent_shape)
        self.optimizer = make_optimizer(loss, cfg)
        self.scheduler = make_scheduler(self.optimizer, cfg, total)
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        self.checkpoint_every, self.eval_fn, self.eval_every = checkpoint_every, eval_fn, eval_every
        self.logger, self.log_every, self.progress = logger, log_every, progress
        self.start, self.history = 0, []
        self._running, self._n_running, self._last_eval, self._done = {}, 0, None, 0
        self._metrics, self._interrupted, self._t0 = {}, False, None
        self._time_before = 0.0  # training wall time of the runs this one resumes (checkpoint extra["train_time_s"])
        if resume and self.checkpoint is not None:
            self._resume()
        self._done = self.start

    def _resume(self) -> None:
        ckpt_path, ddp, cfg = self.checkpoint, self.ddp, self.cfg

        def read():
            return read_checkpoint(ckpt_path, resume=True) if ckpt_path.is_file() else None

        # rank 0 reads the file (other nodes need not see it) and hands it, or its error, to all
        state = read() if ddp is None else ddp.broadcast_from_main(read)
        if state is None:
            return
        check_spec(state["spec"], self.spec, where=f"checkpoint {ckpt_path}")
        check_architecture(state.get("config", {}), cfg, where=f"checkpoint {ckpt_path}")
        self.loss.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        set_chain_columns(self.replay_buffer, state["chains"])  # every rank: all rows (it samples its own)
        self.start = start = int(state["step"])  # the LR schedule now spans `steps` (it may differ from the first run's)
        self.history = list(state.get("extra", {}).get("history", []))
        self._time_before = float(state.get("extra", {}).get("train_time_s", 0.0))
        rng_ranks = state.get("extra", {}).get("rng_ranks")
        if ddp is None or (rng_ranks is not None and len(rng_ranks) == ddp.world_size):
            torch.set_rng_state(state["rng"] if ddp is None else rng_ranks[ddp.rank])
        else:  # another number of ranks than the run saved: fresh streams, continued from the step
            torch.manual_seed(self.seed + start)
            ddp.seed(self.seed + start)
        if self.progress:
            print(f"resumed from {ckpt_path} at step {start}")

    # -- the three parts of a step ---------------------------------------------------------------
    def posterior(self, sample):
        """``self.loss(sample)`` on the training device (bf16 autocast if asked): Langevin on
        ``log p(z0 | tau, y)`` from each trajectory's chain, then ``loss_action`` / ``loss_return`` at the
        sampled ``z0`` (detached). Returns the loss's output tensordict."""
        with torch.autocast(torch.device(self.device or "cpu").type, dtype=torch.bfloat16, enabled=self.bf16):
            return self.loss(sample if self.device is None else sample.to(self.device))

    def mle_step(self, out, sample) -> dict:
        """One AdamW step on ``loss_action + loss_return`` (gradients all-reduced under data parallelism),
        clipped to ``cfg.grad_clip``, and the schedule's step. Returns the step's metrics (floats, but
        ``grad_norm``: a 0-d tensor, so that the step needs one host sync only).

        Raises:
            FloatingPointError: a non-finite loss (on any rank).
        """
        loss, ddp, cfg, step = self.loss, self.ddp, self.cfg, self._done
        objective = out["loss_action"] + out["loss_return"]
        if ddp is not None:  # the ranks agree on the global batch, an interrupt, a non-finite loss
            # a Ctrl-C counts from the step whose all-reduce saw it, on every rank at once
            objective, self._interrupted, ddp_metrics = ddp.objective(loss, out, sample, self._stop.requested)
            if ddp_metrics is None:
                raise FloatingPointError(f"step {step}: non-finite loss on a rank; lower lr or "
                                         "langevin_step_size")
        else:  # one host sync for the finiteness check and the step's metrics
            values = torch.stack([objective.detach().double(), *(out[k].detach().double() for k in STEP_METRICS)])
            objective_value, *values = values.tolist()
            if not math.isfinite(objective_value):
                raise FloatingPointError(f"step {step}: non-finite loss (loss_action={values[0]}, "
                                         f"loss_return={values[1]}); lower lr or langevin_step_size")
        self.optimizer.zero_grad(set_to_none=True)
        objective.backward()
        if ddp is not None:
            ddp.all_reduce_gradients(loss.parameters())
        grad_norm = nn.utils.clip_grad_norm_(loss.parameters(), cfg.grad_clip) if cfg.grad_clip else None
        self.optimizer.step()
        self.scheduler.step()
        metrics = ddp_metrics if ddp is not None else dict(zip(STEP_METRICS, values))
        metrics["lr"] = self.scheduler.get_last_lr()[0]
        if grad_norm is not None:  # a 0-d tensor: read when a log row is written, not here (no second sync)
            metrics["grad_norm"] = grad_norm.detach()
        self._metrics = metrics
        return metrics

    def write_back_chains(self, sample, out) -> None:
        """Store the sampled ``z0`` into the replay buffer rows of ``sample`` (the loss's keys)."""
        self.loss.write_back_chains(self.replay_buffer, sample, out.get(self.loss.tensor_keys.z0).cpu())

    # -- around the steps: resume, Ctrl-C, logging, evaluation, checkpoints ------------------------
    def chains(self) -> dict | None:
        """The chain columns with every rank's rows (on rank 0; ``None`` on the others). Collective."""
        columns = chain_columns(self.replay_buffer)
        return columns if self.ddp is None else self.ddp.gather_chains(columns)

    def save(self, step: int, train_time: float | None = None) -> None:
        """Write the checkpoint at ``step`` (collective under data parallelism: rank 0 writes), with
        ``train_time`` (default: :meth:`train_time` now) as its ``extra["train_time_s"]``."""
        if self.checkpoint is None:
            return
        train_time = self.train_time() if train_time is None else train_time
        columns, extra = self.chains(), {"history": self.history, "train_time_s": train_time, "seed": self.seed}
        if self.ddp is not None:  # collective: every rank takes part, rank 0 writes
            extra.update(rng_ranks=self.ddp.gather_rng(), world_size=self.ddp.world_size)
            if not self.main:
                return
        save_checkpoint(self.checkpoint, loss=self.loss, optimizer=self.optimizer, scheduler=self.scheduler,
                        step=step, chains=columns, spec=self.spec, cfg=self.cfg, extra=extra)

    def evaluate(self, step: int) -> dict:
        """``eval_fn(step, loss, chains)`` on the CPU in eval mode (rank 0), logged; modules back in train mode."""
        columns = self.chains()  # collective under data parallelism: all ranks are at this step
        if not self.main:
            return {}
        self.loss.eval().cpu()
        try:
            metrics = dict(self.eval_fn(step, self.loss, columns) or {})
        finally:
            self.loss.train().to(self.device or "cpu")  # in place: the optimizer keeps its parameters
        self.history.append({"step": step, **metrics})
        _log(self.logger, metrics, step)
        return metrics

    def _after_step(self, bar) -> None:
        for k, v in self._metrics.items():
            self._running[k] = self._running.get(k, 0.0) + v
        self._n_running += 1
        done, total = self._done, self.total
        if done % self.log_every == 0 or done == total:
            avg = {f"train/{k}": float(v) / self._n_running for k, v in self._running.items()}
            self._running, self._n_running = {}, 0
            _log(self.logger, avg, done)
            self.history.append({"step": done, **avg})
            bar.set_postfix(act=f"{avg['train/loss_action']:.3f}", ret=f"{avg['train/loss_return']:.3f}",
                            rerr=f"{avg['train/return_error']:.2f}")
        if self.eval_fn is not None and self.eval_every and done % self.eval_every == 0 and done != total:
            metrics = self.evaluate(done)
            self._last_eval = done
            if self.main:
                bar.write(f"step {done}: " + ", ".join(f"{k}={v:.3g}" for k, v in metrics.items()
                                                       if isinstance(v, (int, float))))
        if self.checkpoint_every and done % self.checkpoint_every == 0 and done != total:
            self.save(done)

    def _stopping(self) -> bool:
        return self._stop.requested if self.ddp is None else self._interrupted

    def __iter__(self):
        from tqdm.auto import tqdm

        self._t0 = time.perf_counter()
        self.loss.train()
        bar = tqdm(range(self.start, self.total), initial=self.start, total=self.total, desc=f"LPT {self.cfg.name}",
                   disable=not self.progress, smoothing=0.05)
        with _StopOnInterrupt() as self._stop:
            for step in bar:
                self._metrics = {}
                yield step
                self._done = step + 1
                self._after_step(bar)
                if self._stopping():
                    break
        bar.close()
        if self._stopping():  # a whole step was taken: the checkpoint resumes there
            self.save(self._done)
            raise TrainingInterrupted(f"training interrupted after step {self._done} of {self.total}"
                                      + (f"; checkpoint saved to {self.checkpoint}" if self.checkpoint
                                         else " (no checkpoint path)"), self._stop.signum or signal.SIGINT)

    def finish(self) -> TrainResult:
        """After the last step: the final evaluation (unless the last step had one) and checkpoint; under
        data parallelism rank 0's buffer gets every rank's chains. Returns the :class:`TrainResult`
        (the model back on the CPU, in eval mode)."""
        total = self.total
        if self.eval_fn is not None and self._last_eval != total:
            self.evaluate(total)
        # the training time ends here: the final checkpoint and the result carry the same figure
        # (writing the checkpoint is not training)
        train_time = self.train_time()
        self.save(total, train_time)
        if self.ddp is not None:  # the returned buffer of rank 0 holds every rank's chains (TrainResult.chains)
            columns = self.chains()
            if self.main:
                set_chain_columns(self.replay_buffer, columns)
        self.loss.eval().cpu()
        return TrainResult(loss=self.loss, replay_buffer=self.replay_buffer, cfg=self.cfg, spec=self.spec,
                           step=total, history=self.history, checkpoint=self.checkpoint, wall_time=train_time)

    def train_time(self) -> float:
        """Seconds of training so far, summed over the runs this one resumes (from the first step of this
        process's loop; a checkpoint carries the sum as ``extra["train_time_s"]``)."""
        return self._time_before + (time.perf_counter() - self._t0 if self._t0 is not None else 0.0)
