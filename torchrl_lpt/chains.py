"""Persistent Langevin chains: one stored ``z0`` per training trajectory.

The chains live in the replay buffer's storage, as the columns ``z0_chain``
``[n_traj, *latent_shape]`` and ``z0_chain_valid`` ``[n_traj]`` (see
``TrajectoryDataset.replay_buffer(latent_shape=...)``), so they are indexed by
trajectory, saved with the buffer (``rb.dumps`` / ``rb.state_dict``) and
reloaded with it. :class:`~torchrl_lpt.objectives.LPTLoss` reads them to
warm-start each chain; :meth:`LPTLoss.write_back_chains <torchrl_lpt.LPTLoss.write_back_chains>`
(the loss's keys) or :func:`write_back_chains` (keys given) stores the sampled ``z0``.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["write_back_chains"]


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
