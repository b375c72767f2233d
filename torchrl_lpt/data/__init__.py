"""The data pipeline: trajectory-return datasets, their replay buffers, readers and the Minari writer.

* :class:`TrajectoryDataset` -- whole trajectories + return ``y`` + index, padded
  (keys of docs/contracts.md), with normalisation statistics and
  :meth:`~TrajectoryDataset.replay_buffer`.
* :class:`Episode` -- one trajectory as every reader yields it (:mod:`~torchrl_lpt.data.episode`).
* :mod:`~torchrl_lpt.data.readers` -- Minari (local root or download), TED tensordicts / replay buffers,
  D4RL-style HDF5.
* :func:`write_minari_dataset` -- atomic Minari writer for generators; the Minari root and paths
  (:mod:`~torchrl_lpt.data.minari_io`).
* :mod:`~torchrl_lpt.data.memmap` -- datasets on disk, larger than memory (memory-mapped rows).
* :mod:`~torchrl_lpt.data.flatten` -- the Dict-observation key order.
* :func:`normalized_score` and reference scores (:mod:`~torchrl_lpt.data.references`).
* :data:`~torchrl_lpt.data.catalog.GENERATORS` -- the names of the datasets :mod:`torchrl_lpt.generators`
  makes (names only: ``data`` imports neither ``envs`` nor ``generators``).
* ``python -m torchrl_lpt.data generate NAME`` / ``info ID`` (:mod:`~torchrl_lpt.data.__main__`, the one
  entry point here that reaches up to the generators).
"""
from .flatten import flatten_observation, flatten_transform, observation_keys
from .episode import Episode
from .minari_io import resolve_root, write_minari_dataset
from .readers import dataset_summary, episodes_from_hdf5, episodes_from_minari, episodes_from_ted, load_minari_dataset
from .references import D4RL_REF_SCORES, d4rl_reference_scores, normalized_score
from .sampling import CropToLongest, LengthProportionalSampler
from .trajectories import TrajectoryDataset

__all__ = [
    "TrajectoryDataset",
    "Episode",
    "LengthProportionalSampler",
    "CropToLongest",
    "write_minari_dataset",
    "load_minari_dataset",
    "dataset_summary",
    "episodes_from_minari",
    "episodes_from_ted",
    "episodes_from_hdf5",
    "resolve_root",
    "observation_keys",
    "flatten_observation",
    "flatten_transform",
    "normalized_score",
    "d4rl_reference_scores",
    "D4RL_REF_SCORES",
]
