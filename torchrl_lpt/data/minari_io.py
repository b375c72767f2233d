"""Minari datasets on disk: the root, the paths, the metadata, and the atomic writer.

Reading (:func:`~torchrl_lpt.data.readers.minari.load_minari_dataset`, the episodes, the summaries) is
:mod:`torchrl_lpt.data.readers.minari`; its names stay importable from here too.

The Minari root is ``root`` when given, else ``$MINARI_DATASETS_PATH``, else
Minari's default ``~/.minari/datasets``. A dataset ``namespace/name-vN`` lives
in ``ROOT/namespace/name-vN/data``.

Minari 0.5.4 reads the root from ``MINARI_DATASETS_PATH`` only, so the
functions here set that variable for the duration of each Minari call
(:func:`minari_root`); they are not meant to run in several threads at once.
"""
from __future__ import annotations

import contextlib
import difflib
import json
import os
import shutil
import uuid
import warnings
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from ..serialization import replace_dir
from .catalog import GENERATORS

__all__ = [
    "resolve_root",
    "minari_root",
    "dataset_path",
    "dataset_exists",
    "list_datasets",
    "closest",
    "missing_dataset_error",
    "write_minari_dataset",
    "read_metadata",
    "refuse_all_zero",
    "describe",
]

_NAMESPACE_FILE = "namespace_metadata.json"


def resolve_root(root: str | os.PathLike | None = None) -> Path:
    """The Minari root: ``root``, else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``."""
    if root is not None:
        return Path(root).expanduser().resolve()
    env = os.environ.get("MINARI_DATASETS_PATH")
    if env:
        return Path(env).expanduser().resolve()
    return Path.home() / ".minari" / "datasets"


@contextlib.contextmanager
def minari_root(root: str | os.PathLike | None):
    """Point Minari at ``root`` (see :func:`resolve_root`) inside the ``with`` block."""
    path = resolve_root(root)
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield path
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def dataset_path(dataset_id: str, root=None) -> Path:
    """``ROOT/dataset_id``, the folder of a dataset (whether or not it exists).

    Raises:
        ValueError: ``dataset_id`` is not of Minari's form ``namespace/name-vN``.
    """
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(dataset_id)
    except (TypeError, ValueError):  # Minari 0.5.4 raises a bare TypeError for an id without "-vN"
        raise ValueError(f"{dataset_id!r} is not a Minari dataset id: expected namespace/name-vN, "
                         "e.g. 'torchrl_lpt/maze2d-umaze-v0'") from None
    return resolve_root(root) / dataset_id


def dataset_exists(dataset_id: str, root=None) -> bool:
    """Whether ``ROOT/dataset_id`` holds a dataset (False for a malformed id)."""
    try:
        return (dataset_path(dataset_id, root) / "data" / "metadata.json").is_file()
    except ValueError:
        return False


def list_datasets(root=None) -> list[str]:
    """Ids of the datasets stored under the root (none if it does not exist: Minari would create it)."""
    import minari

    if not resolve_root(root).is_dir():
        return []
    with minari_root(root), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sorted(minari.list_local_datasets())


def closest(name: str, candidates) -> str | None:
    """The candidate most similar to ``name`` (``difflib``), or None when none is close."""
    hits = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return hits[0] if hits else None


def missing_dataset_error(dataset_id: str, root=None) -> FileNotFoundError:
    """The error for a dataset that is not under the root: what exists there, which generators
    could make one, and the closest of those names."""
    path = resolve_root(root)
    local, generators = list_datasets(path), sorted(GENERATORS)
    guess = closest(dataset_id, local + generators)
    return FileNotFoundError(
        f"Minari dataset {dataset_id!r} not found under {path}"
        + (f"; did you mean {guess!r}?" if guess else ".")
        + f" Local datasets: {', '.join(local) or 'none'}. Generators: {', '.join(generators)} "
        "(`python -m torchrl_lpt.data generate NAME`, or `--dataset NAME` in examples/lpt_d4rl.py). "
        "Another Minari root: `--root DIR` on the command line (Python: root=DIR); a dataset on "
        "Minari's server: download=True in Python (needs a network)."
    )


def read_metadata(dataset_id: str, root=None) -> dict:
    """The raw ``metadata.json`` of a stored dataset (no episode is read)."""
    return json.loads((dataset_path(dataset_id, root) / "data" / "metadata.json").read_text())


def refuse_all_zero(source: str, arrays: Iterable) -> None:
    """Raise if every value of every array is zero: such data carries nothing.

    torchrl 0.15's ``MinariExperienceReplay(load_from_local_minari=True)`` produces
    exactly that; this catches it and any other silent loading failure.
    """
    if all(not np.any(a) for a in arrays):
        raise ValueError(
            f"{source}: every observation and action is zero, so the data did not load (or was never "
            "written). torchrl 0.15's MinariExperienceReplay(load_from_local_minari=True) returns such "
            "zeros; read the dataset with TrajectoryDataset.from_minari instead."
        )


def _leaves(x) -> list:
    """The arrays of a (nested) dict of arrays, or ``[x]``."""
    return [leaf for v in x.values() for leaf in _leaves(v)] if isinstance(x, Mapping) else [x]


def _check_buffer(i: int, ep: Mapping) -> int:
    """Validate one episode buffer of the writer (Minari layout: observations ``[T+1]``, the rest ``[T]``,
    a done flag at the end), return its length ``T``. :func:`~torchrl_lpt.data.episode.check_episode`
    checks the read side (an :class:`Episode`)."""
    missing = [k for k in ("observations", "actions", "rewards", "terminations", "truncations") if k not in ep]
    if missing:
        raise KeyError(f"episode {i}: missing {missing}")
    n = len(ep["rewards"])
    if n == 0:
        raise ValueError(f"episode {i} is empty (0 steps)")

    lengths = {"observations": len(_leaves(ep["observations"])[0]), "actions": len(_leaves(ep["actions"])[0]),
               "terminations": len(ep["terminations"]), "truncations": len(ep["truncations"])}
    expected = {"observations": n + 1, "actions": n, "terminations": n, "truncations": n}
    bad = {k: v for k, v in lengths.items() if v != expected[k]}
    if bad:
        raise ValueError(
            f"episode {i}: {n} rewards, so expected observations [T+1={n + 1}] and actions, terminations, "
            f"truncations [T={n}]; got lengths {bad}"
        )
    if not (ep["terminations"][-1] or ep["truncations"][-1]):
        raise ValueError(f"episode {i}: its last step is neither terminated nor truncated (no done flag)")
    return n


def _as_buffer(ep: Mapping):
    from minari.data_collector import EpisodeBuffer

    return EpisodeBuffer(
        observations=ep["observations"], actions=ep["actions"],
        rewards=np.asarray(ep["rewards"]), terminations=np.asarray(ep["terminations"], dtype=bool),
        truncations=np.asarray(ep["truncations"], dtype=bool), infos=ep.get("infos"),
        seed=ep.get("seed"),
    )


def _move_namespaces(staging: Path, root: Path) -> None:
    """Copy the namespace marker files Minari wrote in ``staging`` to ``root`` where missing."""
    for marker in staging.rglob(_NAMESPACE_FILE):
        target = root / marker.relative_to(staging)
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(marker, target)


def write_minari_dataset(
    dataset_id: str,
    episodes: Iterable[Mapping],
    *,
    root=None,
    observation_space,
    action_space,
    env_spec=None,
    eval_env_spec=None,
    metadata: Mapping | None = None,
    force: bool = False,
) -> Path:
    """Write episodes as a Minari dataset, atomically.

    Episodes are validated, written by ``minari.create_dataset_from_buffers`` into
    a hidden staging folder of the root, then renamed into place, so a failure
    leaves nothing half-written.

    Args:
        dataset_id: ``namespace/name-vN``.
        episodes: dicts with ``observations`` ``[T+1, ...]`` (or a dict of such
            arrays), ``actions`` ``[T, ...]``, ``rewards`` ``[T]``,
            ``terminations`` ``[T]``, ``truncations`` ``[T]``, optional ``infos``
            (dict of ``[T+1, ...]`` arrays) and ``seed``.

    Keyword Args:
        root: the Minari root (see :func:`resolve_root`).
        observation_space, action_space: the gymnasium spaces of the data.
        env_spec: ``EnvSpec``, id or env the data came from (optional: an env that
            is not a registered gymnasium env can pass None).
        eval_env_spec: ``EnvSpec``, id or env to evaluate on (optional).
        metadata: extra JSON-serialisable metadata. ``ref_min_score``,
            ``ref_max_score``, ``num_episodes_average_score``, ``description``,
            ``author``, ``algorithm_name``, ``code_permalink``, ``requirements``
            go to Minari's own fields; any other key is stored as is.
        force: replace an existing dataset of that id.

    Returns:
        the dataset folder, ``ROOT/dataset_id``.
    """
    import minari

    root = resolve_root(root)
    final = dataset_path(dataset_id, root)
    if final.exists() and not force:
        raise FileExistsError(f"dataset {dataset_id!r} already exists at {final}; pass force=True to replace it")
    episodes = list(episodes)
    if not episodes:
        raise ValueError(f"no episodes to write for {dataset_id!r}")
    for i, ep in enumerate(episodes):
        _check_buffer(i, ep)
    refuse_all_zero(f"episodes for {dataset_id!r}",
                    [a for ep in episodes for a in _leaves(ep["observations"]) + _leaves(ep["actions"])])

    extra = dict(metadata or {})
    minari_fields = {k: extra.pop(k) for k in ("ref_min_score", "ref_max_score", "num_episodes_average_score",
                                               "description", "author", "algorithm_name", "code_permalink",
                                               "requirements") if k in extra}
    minari_fields.setdefault("author", "torchrl_lpt")
    minari_fields.setdefault("algorithm_name", "unspecified")
    minari_fields.setdefault("description", f"{dataset_id}, written by torchrl_lpt")
    root.mkdir(parents=True, exist_ok=True)
    staging = root / f".staging-{uuid.uuid4().hex}"
    try:
        with minari_root(staging), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*is set to None.*")
            warnings.filterwarnings("ignore", message=r".*env_spec is None.*")
            dataset = minari.create_dataset_from_buffers(
                dataset_id, [_as_buffer(ep) for ep in episodes], env=env_spec, eval_env=eval_env_spec,
                observation_space=observation_space, action_space=action_space, **minari_fields,
            )
            if extra:
                dataset.storage.update_metadata(extra)
        final.parent.mkdir(parents=True, exist_ok=True)
        _move_namespaces(staging, root)
        replace_dir(staging / dataset_id, final)  # force: the old one swapped out, then deleted
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return final


def describe(values) -> dict:
    """``mean``, ``std``, ``min``, ``max`` of a sequence of numbers."""
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()), "max": float(v.max())}
