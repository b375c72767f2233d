"""Moved: :class:`Episode` to :mod:`torchrl_lpt.data.episode`, the readers to :mod:`torchrl_lpt.data.readers`.

This old import path re-exports their public names (``from torchrl_lpt.data.sources import Episode``).
"""
from .episode import Episode
from .readers import DONE_KEYS, episodes_from_hdf5, episodes_from_minari, episodes_from_ted, iter_minari_episodes
from .readers import segments_at_done

__all__ = ["Episode", "episodes_from_minari", "iter_minari_episodes", "episodes_from_ted", "episodes_from_hdf5",
           "segments_at_done", "DONE_KEYS"]
