"""LPT in TorchRL's :class:`~torchrl.trainers.Trainer`: an offline batch source and an optimization stepper.

TorchRL's ``Trainer`` is built around a collector: it iterates over collected batches and, for each,
runs ``optim_steps_per_batch`` optimization steps. Offline LPT collects nothing, and each of its steps
ends with a write-back (the persistent Langevin chains go back into the replay buffer rows they were
sampled from). Two pieces make it fit:

* :class:`OfflineCollector` -- the collector slot, for data that is already there: ``n`` empty
  batches of one frame, so ``total_frames=n`` means ``n`` rounds of optimization.
* :class:`LPTOptimizationStepper` -- TorchRL's :class:`~torchrl.trainers.OptimizationStepper`
  for one step of Algorithm 1: sample whole trajectories from the replay buffer, the Langevin
  posterior and the loss terms (``loss(sample)``), the MLE gradient step on the sum of the
  ``loss_*`` terms (a ``reduction="none"`` loss is averaged over the batch first), the gradient
  clip and the LR schedule, then the chains written back.

:func:`lpt_trainer` wires both into a ``Trainer``::

    rb = dataset.replay_buffer(cfg.batch_size, sampler="length", latent_shape=cfg.latent_shape)
    trainer = lpt_trainer(loss, rb, optimizer, steps=1000, grad_clip=0.25, scheduler=scheduler)
    trainer.train()

``examples/lpt_trainer.py`` runs it end to end. :class:`~torchrl_lpt.train.TrainingRun` (what
``examples/lpt_d4rl.py`` uses) does the same step and adds resumable checkpoints, evaluation and
data parallelism.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.trainers import OptimizationStepper, Trainer

__all__ = ["OfflineCollector", "LPTOptimizationStepper", "lpt_trainer"]


class OfflineCollector:
    """The ``collector`` of a :class:`~torchrl.trainers.Trainer` that trains on a replay buffer it is given.

    Yields ``n_batches`` empty ``[1]`` tensordicts (one "frame" each) and collects nothing: the
    optimization stepper samples the replay buffer itself. It has what the ``Trainer`` reads of a
    collector (iteration, ``init_random_frames``, ``shutdown``).
    """

    init_random_frames = 0

    def __init__(self, n_batches: int):
        if int(n_batches) < 1:
            raise ValueError(f"OfflineCollector needs n_batches >= 1, got {n_batches}")
        self.n_batches = int(n_batches)

    def __iter__(self):
        for _ in range(self.n_batches):
            yield TensorDict({}, batch_size=[1])

    def __len__(self) -> int:
        return self.n_batches

    def shutdown(self) -> None:
        pass


class LPTOptimizationStepper(OptimizationStepper):
    """One step of Algorithm 1 for TorchRL's ``Trainer`` (``optimization_stepper=``).

    Args:
        replay_buffer: whole trajectories with their chain columns (e.g.
            :meth:`TrajectoryDataset.replay_buffer(..., latent_shape=) <torchrl_lpt.data.TrajectoryDataset.replay_buffer>`),
            under the loss's keys.

    Keyword Args:
        grad_clip: max global gradient norm (the official code's 0.25); None: no clip.
        scheduler: an LR scheduler stepped after every optimizer step (e.g.
            :func:`~torchrl_lpt.factory.make_scheduler`), or None.

    The trainer's ``loss_module`` must be an :class:`~torchrl_lpt.LPTLoss` and its ``optimizer`` the
    one to step. :meth:`step` returns the detached batch means of the ``loss_*`` terms and the
    ``return_error`` diagnostic, which the ``Trainer`` averages and logs; the loss's ``energy_after`` is not
    read, so ``loss.select_out_keys("loss_action", "loss_return", "energy_before", "return_error")`` saves
    its forward (~8-10 % of a step), as :class:`~torchrl_lpt.train.TrainingRun` does.
    """

    def __init__(self, replay_buffer, *, grad_clip: float | None = None, scheduler=None):
        if grad_clip is not None and not grad_clip > 0:
            raise ValueError(f"grad_clip must be > 0 or None, got {grad_clip}")
        self.replay_buffer, self.grad_clip, self.scheduler = replay_buffer, grad_clip, scheduler

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        loss, optimizer = trainer.loss_module, trainer.optimizer
        if optimizer is None:
            raise ValueError("LPTOptimizationStepper steps the Trainer's optimizer: pass optimizer= to the Trainer")
        sample = self.replay_buffer.sample()  # whole trajectories, their returns and stored chains
        out = loss(sample)  # Langevin posterior z0 ~ p(z0 | tau, y), then the loss terms at z0 (detached)
        terms = {k: v.mean() for k, v in out.items() if isinstance(k, str) and k.startswith("loss_")}
        objective = sum(terms.values())
        if not torch.isfinite(objective):
            raise FloatingPointError(f"non-finite LPT loss ({ {k: float(v) for k, v in terms.items()} }); "
                                     "lower lr or langevin_step_size")
        optimizer.zero_grad(set_to_none=True)
        objective.backward()
        if self.grad_clip is not None:
            nn.utils.clip_grad_norm_(loss.parameters(), self.grad_clip)
        optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
        loss.write_back_chains(self.replay_buffer, sample, out)  # where each trajectory's next visit starts
        metrics = {k: v.detach() for k, v in terms.items()}
        if "return_error" in out.keys():
            metrics["return_error"] = out["return_error"].detach().float().mean()
        return TensorDict(metrics, batch_size=[])


def lpt_trainer(loss, replay_buffer, optimizer, *, steps: int, grad_clip: float | None = None, scheduler=None,
                logger=None, log_interval: int = 100, progress_bar: bool = True, **trainer_kwargs):
    """A :class:`~torchrl.trainers.Trainer` that takes ``steps`` LPT steps on ``replay_buffer``.

    Args:
        loss: an :class:`~torchrl_lpt.LPTLoss` (any ``reduction``).
        replay_buffer, grad_clip, scheduler: as :class:`LPTOptimizationStepper`.
        optimizer: over ``loss.parameters()`` (e.g. :func:`~torchrl_lpt.factory.make_optimizer`).

    Keyword Args:
        steps: optimization steps (one per :class:`OfflineCollector` batch).
        logger, log_interval, progress_bar, **trainer_kwargs: go to the ``Trainer`` (hooks can be
            registered on the result as usual, e.g. ``trainer.register_op("post_steps", ...)``).
    """
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return Trainer(collector=OfflineCollector(steps), total_frames=int(steps), frame_skip=1, optim_steps_per_batch=1,
                   loss_module=loss, optimizer=optimizer,
                   optimization_stepper=LPTOptimizationStepper(replay_buffer, grad_clip=grad_clip, scheduler=scheduler),
                   logger=logger, log_interval=log_interval, progress_bar=progress_bar, **trainer_kwargs)
