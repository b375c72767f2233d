"""Data-parallel training over ``torch.distributed``: one shard of trajectories per rank.

:func:`~torchrl_lpt.train.train` uses :class:`DataParallel` when the process is one of
several (``torchrun --nproc_per_node N``, or a process group the caller initialised):

* **Shards.** Rank ``r`` of ``W`` owns the trajectories ``r, r + W, r + 2W, ...``
  (:meth:`DataParallel.owned_rows`): its sampler draws only those, so the posterior of a
  trajectory is always sampled on the same rank and its persistent chain lives there.
  Every rank's replay buffer has all the chain columns; a rank reads and writes only its
  own rows.
* **Global batch.** ``cfg.batch_size`` is the batch of one optimizer step over all ranks;
  each rank samples ``batch_size / W`` trajectories. The per-rank objective is scaled
  so that the *sum* of the ranks' gradients is the gradient of the single-process loss on
  the union of their batches (``loss_action`` is normalised by the number of valid steps
  of the whole global batch, ``loss_return`` by its size), and the gradients are
  all-reduced as one flat buffer after ``backward``. Every rank then clips and steps the
  same gradient, so the replicas stay equal.
* **Checkpoints.** The chains are gathered on rank 0 (each row from its owner) into the
  same ``[n_traj, *latent_shape]`` columns a single process saves, so a checkpoint
  written with ``N`` ranks resumes with any ``M`` (1 included): every rank loads all the
  columns and keeps using its own rows.

Why not ``torch.nn.parallel.DistributedDataParallel``: the loss's forward runs the
Langevin sampler, which freezes the parameters and calls ``torch.autograd.grad`` for
``z0`` several times before the MLE pass, and the evaluation moves the model to the CPU
between steps; DDP's reducer hooks assume neither. The MLE backward is one pass of the
``N + 1`` a step makes, so overlapping its all-reduce with the backward (DDP's buckets)
would save little.
"""
from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from tensordict import TensorDictBase

from .data.sampling import LengthProportionalSampler

__all__ = ["DataParallel", "setup", "launched_by_torchrun"]

# One training step's cross-rank scalars, summed: valid steps, trajectories, Ctrl-C flags,
# non-finite flags, then the metrics weighted by trajectories (averaged over the global batch).
# what each optimizer step reports (the loss outputs averaged over the batch), here and in train.py
# what the training loop logs per step (the loss's energy_after is deselected there: it costs a forward)
STEP_METRICS = ("loss_action", "loss_return", "energy_before", "return_error")


def launched_by_torchrun() -> bool:
    """``WORLD_SIZE`` > 1 in the environment (``torchrun``, ``torch.distributed.run`` or a cluster launcher)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def setup(device: str | torch.device | None = None, timeout_s: float = 1800.0) -> "DataParallel | None":
    """The data-parallel context of this process, or ``None`` when it trains alone.

    Uses the process group when one is initialised with more than one rank; otherwise joins the
    one ``torchrun`` describes (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``):
    backend ``nccl`` when ``device`` is CUDA, ``gloo`` on the CPU.

    Args:
        device: where the model trains (``None``: the CPU).
        timeout_s: how long a collective waits for the other ranks (rank 0 evaluates while the
            others wait in the next step's all-reduce, so this bounds an evaluation).
    """
    if not dist.is_available():
        if launched_by_torchrun():
            raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
        return None
    if not dist.is_initialized():
        if not launched_by_torchrun():
            return None
        cuda = device is not None and torch.device(device).type == "cuda"
        for var in ("RANK", "MASTER_ADDR", "MASTER_PORT"):
            if var not in os.environ:
                raise RuntimeError(f"WORLD_SIZE={os.environ['WORLD_SIZE']} but {var} is not set: launch with "
                                   "torchrun (docs/scaling.md) or initialise torch.distributed yourself")
        if cuda:
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        dist.init_process_group("nccl" if cuda else "gloo", timeout=datetime.timedelta(seconds=timeout_s))
    if dist.get_world_size() == 1:
        return None
    return DataParallel(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


@dataclass
class DataParallel:
    """This rank's place in a data-parallel run and the collectives :func:`~torchrl_lpt.train.train` needs."""

    rank: int
    world_size: int
    local_rank: int = 0

    @property
    def comm_device(self) -> torch.device:
        """Where collectives' tensors must be: this rank's GPU under nccl, else the CPU."""
        if dist.is_initialized() and dist.get_backend() == "nccl":
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")

    @property
    def is_main(self) -> bool:
        """Rank 0: logs, evaluates and writes checkpoints."""
        return self.rank == 0

    def device(self, device):
        """``device`` for this rank: ``"cuda"`` becomes ``cuda:LOCAL_RANK``."""
        if device is None:
            return None
        device = torch.device(device)
        return torch.device("cuda", self.local_rank) if device.type == "cuda" and device.index is None else device

    # ------------------------------------------------------------------ shards
    def local_batch_size(self, batch_size: int) -> int:
        """Trajectories per rank for a global ``batch_size``; ``ValueError`` unless it divides evenly."""
        if batch_size % self.world_size:
            raise ValueError(f"batch_size {batch_size} is the global batch of {self.world_size} ranks and must be "
                             f"a multiple of it (each rank samples batch_size / world_size trajectories)")
        return batch_size // self.world_size

    def owned_rows(self, n_traj: int) -> torch.Tensor:
        """Storage rows (trajectory indices) of this rank's shard: ``rank, rank + W, ...``."""
        if n_traj < self.world_size:
            raise ValueError(f"{n_traj} trajectories cannot be sharded over {self.world_size} ranks "
                             "(each rank needs at least one)")
        return torch.arange(self.rank, n_traj, self.world_size)

    def sampler(self, dataset, kind: str) -> LengthProportionalSampler:
        """A sampler of this rank's shard: ``"uniform"`` over its rows or ``"length"``-proportional among them."""
        if kind not in ("uniform", "length"):
            raise ValueError(f"data-parallel training samples shards with 'uniform' or 'length', got {kind!r}")
        weights = torch.zeros(len(dataset), dtype=torch.float64)
        rows = self.owned_rows(len(dataset))
        weights[rows] = 1.0 if kind == "uniform" else dataset.lengths[rows].double()
        return LengthProportionalSampler(weights)

    def seed(self, seed: int) -> None:
        """Give ranks > 0 their own stream (sampling, Langevin noise, dropout); rank 0 keeps a single process's."""
        if self.rank:
            torch.manual_seed(int(np.random.SeedSequence([seed, self.rank]).generate_state(1)[0]))

    # ------------------------------------------------------------ collectives
    def broadcast_module(self, module: torch.nn.Module) -> None:
        """Rank 0's parameters and buffers onto every rank."""
        for t in module.state_dict().values():
            if t.device == self.comm_device:
                dist.broadcast(t, 0)
            else:  # a CPU buffer under nccl
                moved = t.to(self.comm_device)
                dist.broadcast(moved, 0)
                t.copy_(moved)

    def broadcast_from_main(self, fn):
        """Run ``fn()`` on rank 0 and hand its result to every rank; an exception it raises is raised on all."""
        box = [None, None]
        if self.is_main:
            try:
                box[0] = fn()
            except Exception as err:  # re-raised on every rank below, so none waits forever
                box[1] = err
        dist.broadcast_object_list(box, 0)
        if box[1] is not None:
            raise box[1]
        return box[0]

    def objective(self, loss, out: TensorDictBase, sample: TensorDictBase, stop: bool):
        """This rank's share of the global-batch objective, and what the ranks agree on for the step.

        Returns:
            ``(objective, stop, metrics)``: the scalar to ``backward`` (the sum of the ranks'
            gradients is the union batch's), whether any rank was interrupted, and the
            step's metrics averaged over the global batch (``None`` where they are not finite).
        """
        mask = sample.get(loss.tensor_keys.mask, None)
        obs = sample.get(loss.tensor_keys.observation)
        n_traj = obs.shape[0]
        n_valid = mask.sum() if mask is not None else torch.tensor(obs.shape[0] * obs.shape[1])
        local = out["loss_action"] + out["loss_return"]
        dev = self.comm_device
        stats = torch.stack([n_valid.double().to(dev), torch.tensor(float(n_traj), dtype=torch.float64, device=dev),
                             torch.tensor(float(stop), dtype=torch.float64, device=dev),
                             (~torch.isfinite(local.detach())).double().to(dev),
                             *(out[k].detach().double().to(dev) * n_traj for k in STEP_METRICS)])
        dist.all_reduce(stats)
        stats = stats.cpu()  # one host sync per step, as the single-process loop's .item() calls
        total_valid, total_traj = stats[0], stats[1]
        share_valid = (n_valid.clamp_min(1).cpu().double() / total_valid.clamp_min(1)).item()
        objective = out["loss_action"] * share_valid + out["loss_return"] * (n_traj / total_traj.item())
        metrics = None if stats[3] > 0 else {k: float(v / total_traj) for k, v in zip(STEP_METRICS, stats[4:])}
        return objective, bool(stats[2] > 0), metrics

    def all_reduce_gradients(self, parameters) -> None:
        """Sum the gradients of every rank (one flat buffer); a parameter without one counts as zero."""
        params = [p for p in parameters if p.requires_grad]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in params]).to(self.comm_device)
        dist.all_reduce(flat)
        offset = 0
        for p in params:
            n = p.numel()
            p.grad.copy_(flat[offset:offset + n].view_as(p.grad))  # copy_ moves back if needed
            offset += n

    def gather_chains(self, chains: dict) -> dict | None:
        """Every rank's own rows of the chain columns, assembled on rank 0 (``None`` elsewhere)."""
        n = chains["z0_chain"].shape[0]
        out = {}
        for key in ("z0_chain", "z0_chain_valid"):
            mine = chains[key].contiguous().to(self.comm_device)
            if mine.dtype == torch.bool:  # not every backend moves bool tensors
                mine = mine.to(torch.uint8)
            parts = [torch.empty_like(mine) for _ in range(self.world_size)] if self.is_main else None
            dist.gather(mine, parts, dst=0)
            if self.is_main:
                full = torch.empty_like(mine)
                for rank, part in enumerate(parts):
                    rows = torch.arange(rank, n, self.world_size)
                    full[rows] = part[rows]
                out[key] = full.to(device=chains[key].device, dtype=chains[key].dtype)
        return out if self.is_main else None

    def gather_rng(self) -> list | None:
        """Every rank's torch RNG state, on rank 0 (``None`` elsewhere)."""
        states = [None] * self.world_size if self.is_main else None
        dist.gather_object(torch.get_rng_state(), states, dst=0)
        return states
