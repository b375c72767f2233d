"""Readers: every data format this package reads, each ending in the same list of :class:`~torchrl_lpt.data.Episode`.

* :mod:`.minari` -- Minari datasets from a local root (or a download): :func:`load_minari_dataset`,
  :func:`iter_minari_episodes` / :func:`episodes_from_minari`, :func:`dataset_summary`;
* :mod:`.ted` -- TorchRL's step-wise data: TED tensordicts ``[N]`` / ``[B, T]``, replay buffers,
  storages (:func:`episodes_from_ted`);
* :mod:`.hdf5` -- D4RL-style HDF5 files (:func:`episodes_from_hdf5`);
* :mod:`.kitchen` -- what Franka Kitchen data (Minari's ``D4RL/kitchen/*``) need on top of the Minari
  reader: returns as the number of target tasks completed (:func:`kitchen_task_rewards`).

:class:`~torchrl_lpt.data.TrajectoryDataset` (``from_minari`` / ``from_ted`` / ``from_hdf5``) pads the
episodes into trajectory-return pairs. A new format: a module here yielding ``Episode``s, and a
``TrajectoryDataset.from_...`` constructor.
"""
from ._common import segments_at_done
from .hdf5 import episodes_from_hdf5
from .minari import dataset_summary, episodes_from_minari, format_summary, iter_minari_episodes, load_minari_dataset
from .ted import DONE_KEYS, episodes_from_ted

__all__ = ["load_minari_dataset", "episodes_from_minari", "iter_minari_episodes", "dataset_summary",
           "format_summary", "episodes_from_ted", "DONE_KEYS", "episodes_from_hdf5", "segments_at_done"]
