"""D4RL-style HDF5 files -> :class:`Episode` lists (what :meth:`~torchrl_lpt.data.TrajectoryDataset.from_hdf5` reads)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..episode import Episode
from ._common import continuous, segments_at_done

__all__ = ["episodes_from_hdf5"]

_HDF5_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")


def episodes_from_hdf5(path: str | Path) -> list[Episode]:
    """Split a D4RL-style HDF5 file into episodes at ``terminals | timeouts``.

    The file holds ``observations`` ``[N, obs_dim]``, ``actions`` ``[N, act_dim]``,
    ``rewards``, ``terminals``, ``timeouts`` ``[N]``, and optionally
    ``next_observations`` ``[N, obs_dim]`` (D4RL's locomotion files have it: the
    last one of each trajectory becomes ``final_observation``). As in D4RL's
    loaders and the official LPT code, the steps after the last done flag form a
    last trajectory (not terminated: the data end there). A trajectory is
    ``terminated`` when its last step has ``terminals`` set.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no HDF5 file at {path}")
    with h5py.File(path, "r") as f:
        missing = [k for k in _HDF5_KEYS if k not in f]
        if missing:
            raise KeyError(f"{path}: missing datasets {missing}; expected {list(_HDF5_KEYS)}, found {sorted(f.keys())}")
        arrays = {k: f[k][()] for k in _HDF5_KEYS}
        next_obs = f["next_observations"][()] if "next_observations" in f else None
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: all datasets must have the same length N, got {lengths}")
    if not lengths["rewards"]:
        raise ValueError(f"{path}: the file holds no transitions")
    done = arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool)
    if not done.any():
        raise ValueError(f"{path}: no step has terminals or timeouts set, so trajectories cannot be delimited")
    obs = arrays["observations"].astype(np.float32).reshape(lengths["rewards"], -1)
    action = continuous(arrays["actions"])
    reward = arrays["rewards"].astype(np.float64).reshape(-1)
    terminal = arrays["terminals"].astype(bool).reshape(-1)
    if next_obs is not None:
        next_obs = next_obs.astype(np.float32).reshape(len(obs), -1)
        if next_obs.shape != obs.shape:
            raise ValueError(f"{path}: next_observations has shape {next_obs.shape}, observations {obs.shape}")
    return [Episode(obs[a:b], action[a:b], reward[a:b], terminated=bool(terminal[b - 1]),
                    final_observation=None if next_obs is None else next_obs[b - 1])
            for a, b in segments_at_done(done)]
