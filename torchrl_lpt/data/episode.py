"""``Episode``: one trajectory as every reader yields it, and the check a dataset makes of it.

The readers (:mod:`torchrl_lpt.data.readers`) end in lists of :class:`Episode`;
:class:`~torchrl_lpt.data.TrajectoryDataset` and :mod:`~torchrl_lpt.data.memmap` pad them into
trajectory-return pairs. The step rewards, how each trajectory ended (terminated or truncated) and the
observation after its last action travel along for the baselines (DT's return-to-go, CQL / IQL
transitions); LPT reads only their sum.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["Episode", "check_episode"]


class Episode(NamedTuple):
    """One trajectory, ``T`` steps.

    Attributes:
        observation: float32 ``[T, obs_dim]`` (flattened, un-normalised).
        action: float32 ``[T, act_dim]``; one-hot ``[T, n_actions]`` when discrete.
        reward: float64 ``[T]`` step rewards.
        action_mask: bool ``[T, n_actions]`` legal actions, or None.
        terminated: whether the last step ended the task (True) or the trajectory was cut
            (False: truncated, a timeout, or the end of the data); None when the source
            does not say.
        final_observation: float32 ``[obs_dim]``, the observation after the last action
            (a value target bootstraps from it when the trajectory was truncated), or None.
    """

    observation: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    action_mask: np.ndarray | None = None
    terminated: bool | None = None
    final_observation: np.ndarray | None = None

    # the fields with one entry per step
    STEP_FIELDS = ("observation", "action", "reward", "action_mask")


def check_episode(ep: Episode, first: Episode, where: str) -> None:
    """Equal lengths within the episode, finite values, equal feature shapes across episodes."""
    fields = [f for f in Episode.STEP_FIELDS if getattr(ep, f) is not None]
    lengths = {f: len(getattr(ep, f)) for f in fields}
    if len(set(lengths.values())) != 1 or not lengths["reward"]:
        raise ValueError(f"{where} has mismatched or zero lengths {lengths}")
    for f in ("observation", "action", "reward"):
        # a NaN would otherwise surface as a "non-finite loss" at the first gradient step
        bad = ~np.isfinite(np.asarray(getattr(ep, f), dtype=np.float64))
        if bad.any():
            step = int(np.argwhere(bad)[0][0])
            raise ValueError(f"{where}: {f} has NaN/inf at step {step} (of {lengths[f]}); "
                             "drop or repair such trajectories before building the dataset")
    if (ep.action_mask is None) != (first.action_mask is None):
        raise ValueError(f"{where}: action_mask must be given for every trajectory or for none")
    for f in fields:
        if getattr(ep, f).shape[1:] != getattr(first, f).shape[1:]:
            raise ValueError(f"{where}: {f} has feature shape {getattr(ep, f).shape[1:]}, "
                             f"trajectory 0 has {getattr(first, f).shape[1:]}")
    if ep.final_observation is not None and np.shape(ep.final_observation) != ep.observation.shape[1:]:
        raise ValueError(f"{where}: final_observation has shape {np.shape(ep.final_observation)}, "
                         f"expected the observation's {ep.observation.shape[1:]}")
