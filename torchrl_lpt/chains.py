"""Persistent Langevin chains: one stored ``z0`` per training trajectory.

The chains live in the replay buffer's storage, as the columns ``z0_chain``
``[n_traj, *latent_shape]`` and ``z0_chain_valid`` ``[n_traj]`` (see
``TrajectoryDataset.replay_buffer(latent_shape=...)``), so they are indexed by
trajectory, saved with the buffer (``rb.dumps`` / ``rb.state_dict``) and
reloaded with it. :class:`~torchrl_lpt.objectives.LPTLoss` reads them to
warm-start each chain; :meth:`LPTLoss.write_back_chains <torchrl_lpt.LPTLoss.write_back_chains>`
(the loss's keys) or :func:`write_back_chains` (keys given) stores the sampled ``z0``;
:func:`chain_columns` / :func:`set_chain_columns` export and restore them (checkpoints).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["write_back_chains", "chain_columns", "set_chain_columns"]


def write_back_chains(
    replay_buffer,
    sample: TensorDictBase,
    z0: torch.Tensor | TensorDictBase,
    *,
    index_key: NestedKey = "index",
    chain_key: NestedKey = "z0_chain",
    valid_key: NestedKey = "z0_chain_valid",
    z0_key: NestedKey = "z0",
) -> None:
    """Store the sampled ``z0`` into the storage rows the batch came from.

    Args:
        replay_buffer: a TorchRL replay buffer whose storage has ``chain_key`` / ``valid_key``.
        sample: the batch as sampled (it carries the storage ``index_key``, ``[B]``).
        z0: ``[B, *latent_shape]``, or the loss output tensordict holding it at ``z0_key``.

    Keyword Args:
        index_key, chain_key, valid_key, z0_key: keys (nested keys fine). With an
            :class:`~torchrl_lpt.LPTLoss` whose keys were remapped, call
            ``loss.write_back_chains(rb, sample, out)``, which passes the loss's keys.
    """
    if isinstance(z0, TensorDictBase):
        value = z0.get(z0_key, None)
        if value is None:
            raise KeyError(f"write_back_chains: the loss output has no {z0_key!r}; it has "
                           f"{sorted(map(str, z0.keys(True)))} (pass z0_key=, or use loss.write_back_chains)")
        z0 = value
    if index_key not in sample.keys(True):
        raise KeyError(
            f"write_back_chains: the sample has no {index_key!r}; sample it from a TensorDictReplayBuffer "
            "(which adds the storage index) and keep that key"
        )
    index = sample.get(index_key)
    storage = replay_buffer.storage
    row = storage[index[:1]]
    if chain_key not in row.keys(True):
        raise KeyError(
            f"write_back_chains: the buffer's storage has no {chain_key!r} column (it has "
            f"{sorted(map(str, row.keys(True, True)))}); build it with TrajectoryDataset.replay_buffer(..., "
            "latent_shape=...) or add zeros [n, *latent_shape] under that key"
        )
    column = row.get(chain_key)
    z0 = z0.detach().to(device=column.device, dtype=column.dtype)
    storage.set(
        index,
        TensorDict({chain_key: z0, valid_key: torch.ones(index.shape, dtype=torch.bool)}, batch_size=index.shape),
    )


def _all_rows(rb) -> torch.Tensor:
    return torch.arange(len(rb.storage))  # one row per trajectory (TrajectoryDataset.replay_buffer)


def chain_columns(rb) -> dict:
    """A copy of the buffer's chain columns: ``{"z0_chain": [n_traj, *latent_shape], "z0_chain_valid": [n_traj]}``."""
    rows = rb.storage.get(_all_rows(rb)).select("z0_chain", "z0_chain_valid")
    return {"z0_chain": rows["z0_chain"].clone(), "z0_chain_valid": rows["z0_chain_valid"].clone()}


def set_chain_columns(rb, chains: dict) -> None:
    """Restore the chain columns of every row (a checkpoint's ``chains``); ``ValueError`` on another shape."""
    index = _all_rows(rb)
    expected = rb.storage.get(index[:1])["z0_chain"].shape[1:]
    if tuple(chains["z0_chain"].shape) != (len(index), *expected):
        raise ValueError(f"checkpoint chains have shape {tuple(chains['z0_chain'].shape)}, the replay buffer "
                         f"expects {(len(index), *expected)} (n_traj, *latent_shape)")
    rb.storage.set(index, TensorDict({"z0_chain": chains["z0_chain"], "z0_chain_valid": chains["z0_chain_valid"]},
                                     batch_size=[len(index)]))
