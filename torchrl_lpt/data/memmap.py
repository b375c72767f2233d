"""Trajectory datasets on disk, for data larger than memory.

A dataset folder holds the rows of :class:`~torchrl_lpt.data.TrajectoryDataset`'s ``data``
(``observation [n_traj, H_max, obs_dim]``, ...) as memory-mapped files, written through
TorchRL's ``LazyMemmapStorage`` (one ``.memmap`` file per key, tensordict's layout), and
``dataset.json`` with what the rows do not say (return normalisation, observation
statistics, metadata)::

    PATH/trajectories/   observation.memmap, action.memmap, mask.memmap, ..., meta.json
    PATH/dataset.json

:meth:`TrajectoryDataset.from_memmap <torchrl_lpt.data.TrajectoryDataset.from_memmap>` opens it without reading the rows: the replay buffer
(:meth:`~torchrl_lpt.data.TrajectoryDataset.replay_buffer`) is the same ``TensorStorage``
over the memory-mapped tensordict, so a batch reads its own rows from disk (through the
page cache) and nothing else; the chain columns it adds are in memory
(``n_traj * prod(latent_shape)`` floats, a small fraction of the trajectories).

:func:`write_memmap` builds the folder from episodes with two passes over them and at most
``chunk`` episodes in memory (e.g. :func:`minari_to_memmap` streams a Minari dataset's
files); :func:`save_memmap` writes a dataset that is already in memory. Both write to
``PATH.tmp`` and rename it onto ``PATH`` last, so a folder at ``PATH`` is always whole.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage

from .minari_io import refuse_all_zero
from .episode import MIN_STD, Episode, check_episode, pad_episodes, return_normalisation
from .readers.minari import iter_minari_episodes, load_minari_dataset

__all__ = ["save_memmap", "write_memmap", "read_memmap", "minari_to_memmap", "json_value"]

FORMAT_VERSION = 1
_ROWS, _INFO = "trajectories", "dataset.json"


def _begin(path) -> tuple[Path, Path]:
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; a memmap dataset is written to a new folder (delete it to rewrite)")
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():  # a write that was cut: never read, safe to replace
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return path, tmp


def _finish(tmp: Path, path: Path, info: dict) -> Path:
    (tmp / _INFO).write_text(json.dumps({"version": FORMAT_VERSION, **info}, indent=1, default=json_value))
    tmp.rename(path)
    return path


def json_value(x):
    """JSON for what metadata may hold beyond JSON's types (numpy scalars and arrays, sets)."""
    if isinstance(x, (set, frozenset)):
        return sorted(x, key=str)
    return x.tolist() if hasattr(x, "tolist") else str(x)


def _info(n_actions, return_loc, return_scale, metadata, obs_loc, obs_scale) -> dict:
    return {"n_actions": n_actions, "return_loc": float(return_loc), "return_scale": float(return_scale),
            "metadata": metadata, "obs_loc": [float(x) for x in obs_loc], "obs_scale": [float(x) for x in obs_scale]}


def save_memmap(dataset, path, *, chunk: int = 256) -> Path:
    """Write ``dataset`` (rows, normalisation, metadata) to the new folder ``path``, ``chunk`` rows at a time."""
    path, tmp = _begin(path)
    storage = LazyMemmapStorage(len(dataset), scratch_dir=tmp / _ROWS, existsok=True)
    for start in range(0, len(dataset), chunk):
        rows = torch.arange(start, min(start + chunk, len(dataset)))
        storage.set(rows, dataset.data[rows])
    info = _info(dataset.n_actions, dataset.return_loc, dataset.return_scale, dataset.metadata, dataset.obs_loc,
                 dataset.obs_scale)
    return _finish(tmp, path, info)


def write_memmap(path, episodes: Callable[[], Iterable[Episode]] | Sequence[Episode], *,
                 n_actions: int | None = None, source: str = "episodes", return_loc: float | None = None,
                 return_scale: float | None = None, metadata: dict | None = None, chunk: int = 256) -> Path:
    """Pad episodes into a memmap dataset folder without holding more than ``chunk`` of them.

    The same dataset as :meth:`TrajectoryDataset.from_episodes` (same checks, keys,
    normalisation), on disk.

    Args:
        path: the new folder.
        episodes: a list, or a callable returning a fresh iterator (it is read twice: sizes and
            statistics first, then the rows).

    Keyword Args:
        n_actions, source, return_loc, return_scale, metadata: as :meth:`TrajectoryDataset.from_episodes`.
        chunk: episodes padded and written at a time.
    """
    read = episodes if callable(episodes) else (lambda: iter(episodes))
    path = Path(path)
    if path.exists():  # before the first pass, which can be long
        raise FileExistsError(f"{path} exists; a memmap dataset is written to a new folder (delete it to rewrite)")
    # pass 1: checks, sizes, which per-trajectory keys every episode has, observation moments (Chan's merge)
    first, n, horizon, all_terminated, all_final, nonzero = None, 0, 0, True, True, False
    count, mean, m2, returns = 0, None, None, []
    for ep in read():
        first = ep if first is None else first
        check_episode(ep, first, f"{source}: trajectory {n}")
        n, horizon = n + 1, max(horizon, len(ep.reward))
        all_terminated &= ep.terminated is not None
        all_final &= ep.final_observation is not None
        nonzero = nonzero or bool(np.any(ep.observation) or np.any(ep.action))
        returns.append(float(np.sum(ep.reward)))
        x = np.asarray(ep.observation, dtype=np.float32).astype(np.float64)
        k, mu = len(x), x.mean(0)
        if mean is None:
            count, mean, m2 = k, mu, ((x - mu) ** 2).sum(0)
        else:
            delta = mu - mean
            total = count + k
            mean = mean + delta * k / total
            m2 = m2 + ((x - mu) ** 2).sum(0) + delta ** 2 * count * k / total
            count = total
    if not n:
        raise ValueError(f"{source}: no trajectories (empty dataset)")
    if not nonzero:
        refuse_all_zero(source, [np.zeros(1)])
    std = np.sqrt(m2 / count)
    obs_loc = torch.from_numpy(mean).float()
    obs_scale = torch.where(torch.from_numpy(std) < MIN_STD, torch.ones(len(std), dtype=torch.float64),
                            torch.from_numpy(std)).float()
    metadata = {**(metadata or {}), "source": source}
    return_loc, return_scale = return_normalisation(returns, source=source, metadata=metadata,
                                                    return_loc=return_loc, return_scale=return_scale)

    # pass 2: the rows, chunk by chunk
    path, tmp = _begin(path)
    storage = LazyMemmapStorage(n, scratch_dir=tmp / _ROWS, existsok=True)
    drop = [k for k, keep in (("terminated", all_terminated), ("final_observation", all_final)) if not keep]
    start, buffer = 0, []

    def flush():
        rows = pad_episodes(buffer, horizon).exclude(*drop)
        rows["traj_index"] = torch.arange(start, start + len(buffer))
        storage.set(rows["traj_index"], rows)

    for i, ep in enumerate(read()):
        if i >= n:
            raise RuntimeError(f"{source}: the episodes changed between the two passes ({n} first, more now)")
        buffer.append(ep)
        if len(buffer) == chunk:
            flush()
            start, buffer = start + len(buffer), []
    if buffer:
        flush()
        start += len(buffer)
    if start != n:
        raise RuntimeError(f"{source}: the episodes changed between the two passes ({n} first, {start} now)")
    return _finish(tmp, path, _info(n_actions, return_loc, return_scale, metadata, obs_loc, obs_scale))


def minari_to_memmap(dataset_id: str, path, root=None, *, chunk: int = 256, **kwargs) -> Path:
    """Stream a local Minari dataset into a memmap dataset folder (the episodes are read from its files
    ``chunk`` at a time, twice); ``**kwargs`` as :func:`write_memmap`. Open it with ``TrajectoryDataset.from_memmap``."""
    dataset = load_minari_dataset(dataset_id, root)
    space = dataset.action_space
    n_actions = int(space.n) if isinstance(space, spaces.Discrete) else None
    raw = dataset.storage.metadata
    metadata = {k: v for k, v in raw.items() if k not in ("observation_space", "action_space", "torchrl_lpt")}
    metadata.update(raw.get("torchrl_lpt") or {})
    return write_memmap(path, lambda: iter_minari_episodes(dataset), n_actions=n_actions, source=dataset_id,
                        metadata=metadata, chunk=chunk, **kwargs)


def read_memmap(path) -> tuple[TensorDict, dict]:
    """The rows of the dataset folder ``path``, left on disk (memory-mapped, read as they are indexed), and
    its statistics and metadata (``n_actions``, ``return_loc`` / ``return_scale``, ``obs_loc`` / ``obs_scale``,
    ``metadata``). :meth:`TrajectoryDataset.from_memmap <torchrl_lpt.data.TrajectoryDataset.from_memmap>`
    makes them a dataset.

    Tensors and JSON only: a folder holding a pickled field (which could run code) is a ``ValueError``."""
    path = Path(path)
    info_file = path / _INFO
    if not info_file.is_file() or not (path / _ROWS / "meta.json").is_file():
        hint = f" ({path.name}.tmp next to it is a write that was cut)" if path.with_name(path.name + ".tmp").exists() \
            else ""
        raise FileNotFoundError(f"{path} is not a torchrl_lpt memmap dataset: it needs {_INFO} and {_ROWS}/ "
                                f"(written by save_memmap / write_memmap){hint}")
    info = json.loads(info_file.read_text())
    if info.get("version", FORMAT_VERSION) > FORMAT_VERSION:
        raise ValueError(f"{path} has memmap format version {info['version']}; this torchrl_lpt reads "
                         f"version {FORMAT_VERSION} and older")
    try:  # tensordict would unpickle a non-tensor field (pickle.pkl), which runs any code it carries
        data = TensorDict.load_memmap(path / _ROWS, allow_pickle=False)
    except RuntimeError as err:
        if "pickle" not in str(err).lower():
            raise
        raise ValueError(f"{path} was not opened: {path / _ROWS} holds a pickled non-tensor field, which only "
                         "pickle can rebuild, and pickle runs whatever code a file carries; torchrl_lpt writes "
                         "tensors only there (save_memmap / write_memmap), so this folder was written by other "
                         "code. Rewrite it from its source data") from None
    return data, info
