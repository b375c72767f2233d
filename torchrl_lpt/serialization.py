"""Files that hold tensors and plain data only, so that opening one never runs code.

A file from ``torch.save`` is a pickle, and a full unpickle calls whatever its objects name
(``os.system`` included): a shared checkpoint could run any command on the machine that opens it.
So torchrl_lpt writes tensors and plain containers only (:func:`to_plain`) and reads every file
with :func:`safe_load` (``torch.load(weights_only=True)``: torch's restricted unpickler, which
refuses any class or function outside its allow-list before building anything), then checks
that nothing but tensors and plain containers came back. Files that need full pickle (written by
an older version, or holding other objects) are refused with :class:`UnsafeCheckpointError`;
:func:`convert_checkpoint` re-saves one in the safe format once the user states they trust it
(``python -m torchrl_lpt.checkpoint convert OLD NEW --trust-checkpoint``).
"""
from __future__ import annotations

import enum
import os
import re
import shutil
import uuid
from collections import OrderedDict
from pathlib import Path, PurePath

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["UnsafeCheckpointError", "atomic_save", "replace_dir", "safe_load", "to_plain", "convert_checkpoint", "CONVERT_COMMAND"]

CONVERT_COMMAND = "python -m torchrl_lpt.checkpoint convert {old} {new} --trust-checkpoint"
_SCALARS = (type(None), bool, int, float, complex, str, torch.dtype, torch.device)
_CONTAINERS = (dict, OrderedDict, list, tuple)


class UnsafeCheckpointError(ValueError):
    """A file that only full pickle can open (it names classes or functions beyond tensors and plain
    containers). Not opened: full pickle would run whatever code it carries."""


def to_plain(obj, where: str = "state"):
    """``obj`` as tensors and plain containers only, what :func:`safe_load` reads back.

    numpy arrays become tensors and numpy scalars Python numbers, a ``TensorDict`` its nested dict
    (``td.to_dict()``), a path its string, an enum member its value; a container is rebuilt only
    if something in it changed (a state dict keeps its ``_metadata``).

    Raises:
        TypeError: a value of another kind, named by its place in ``obj`` (``where``).
    """
    if isinstance(obj, torch.Tensor):
        return obj if type(obj) in (torch.Tensor, torch.nn.Parameter) else obj.as_subclass(torch.Tensor)
    if isinstance(obj, enum.Enum):
        return to_plain(obj.value, where)
    if type(obj) in _SCALARS:
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise TypeError(f"cannot write {where} to a checkpoint: a numpy array of Python objects")
        return torch.from_numpy(np.array(obj))  # a copy: the tensor must not share a buffer torch cannot own
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, TensorDictBase):
        return to_plain(obj.to_dict(), where)
    if isinstance(obj, dict):
        items = [(to_plain(k, f"a key of {where}"), to_plain(v, f"{where}[{k!r}]")) for k, v in obj.items()]
        if type(obj) in (dict, OrderedDict) and all(a is k and b is v for (a, b), (k, v) in zip(items, obj.items())):
            return obj
        return dict(items)
    if isinstance(obj, (list, tuple)):
        values = [to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        if type(obj) in (list, tuple) and all(a is b for a, b in zip(values, obj)):
            return obj
        return values if isinstance(obj, list) else tuple(values)
    raise TypeError(f"cannot write {where} to a checkpoint: it is a {type(obj).__module__}.{type(obj).__qualname__}; "
                    "checkpoints hold tensors, numbers, strings, None and dicts / lists / tuples of them, so that "
                    "opening one cannot run code (convert it to plain data first, e.g. a dataclass with asdict)")


def _first_non_plain(obj, where: str = "state") -> str | None:
    """The place and type of the first value :func:`safe_load` must not hand back, or ``None``."""
    if isinstance(obj, torch.Tensor):
        return None if type(obj) in (torch.Tensor, torch.nn.Parameter) else f"{where}: a {type(obj).__qualname__}"
    if type(obj) in _SCALARS or isinstance(obj, torch.Size):
        return None
    if type(obj) in _CONTAINERS:
        pairs = obj.items() if isinstance(obj, dict) else enumerate(obj)
        for k, v in pairs:
            found = _first_non_plain(v, f"{where}[{k!r}]")
            if found:
                return found
        return None
    return f"{where}: a {type(obj).__module__}.{type(obj).__qualname__}"


def atomic_save(obj, path) -> Path:
    """``torch.save`` of :func:`to_plain` ``(obj)`` to ``PATH.tmp``, flush it to disk, then ``os.replace``
    it onto ``PATH``.

    A process killed at any point (even ``kill -9``) leaves either the previous ``PATH``
    or the new one, never half a file; a stale ``PATH.tmp`` is overwritten by the next save.

    Raises:
        TypeError: ``obj`` holds a value that is not plain data (:func:`to_plain`); nothing is written.
    """
    obj = to_plain(obj)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())  # the rename must not reach the disk before the data (power loss)
    os.replace(tmp, path)
    if hasattr(os, "O_DIRECTORY"):  # POSIX: make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return path


def _unsafe(path: Path, found: str) -> UnsafeCheckpointError:
    new = path.with_name(path.stem + "-safe" + path.suffix)
    return UnsafeCheckpointError(
        f"{path} was not opened: it holds objects other than tensors and plain data ({found}), which only full "
        f"pickle can rebuild, and full pickle runs whatever code a file carries. torchrl_lpt writes tensors and "
        f"plain data only, so this file was written by an older torchrl_lpt version or by other code. If you "
        f"trust where it came from, convert it once (that unpickles it in full): "
        + CONVERT_COMMAND.format(old=path, new=new))


def safe_load(path):
    """Open a file written by ``torch.save`` without running any code it may carry.

    ``torch.load(path, map_location="cpu", weights_only=True)``, then a check that only tensors and
    plain containers (dict, list, tuple; numbers, strings, None) came back.

    Raises:
        FileNotFoundError: no such file.
        UnsafeCheckpointError: (a ``ValueError``) the file holds other objects: written by an older
            version or by other code (the message says how to convert it).
        ValueError: the file is truncated or not a torch file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        # weights_only=True passed explicitly: TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD cannot turn it off
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a cut zip archive, a pickle of something else, ...: torch raises many kinds
        text = str(err)
        if "Weights only load failed" in text:  # the restricted unpickler refused a global, before building it
            named = re.search(r"GLOBAL ([\w.]+)", text)
            raise _unsafe(path, f"its pickle names {named.group(1)}" if named else "its pickle needs more than plain "
                          "data") from None
        reason = text.strip().splitlines()[0].split(". ")[0] if text.strip() else type(err).__name__
        raise ValueError(
            f"checkpoint {path} cannot be read ({reason}): the file is truncated or not a torch checkpoint "
            f"({path.stat().st_size} bytes). Our own writes never leave a cut file (they go through "
            f"{path.name}.tmp), so it was copied or replaced partially; delete it to start over."
        ) from None
    found = _first_non_plain(state)
    if found:  # a class some library allow-listed for everyone (e.g. tensordict's TensorDict): not ours
        raise _unsafe(path, found)
    return state


def convert_checkpoint(old, new, *, trust_checkpoint: bool = False) -> Path:
    """Re-save a file that needs full pickle (an older version's) as tensors and plain data.

    This unpickles ``old`` in full, which runs any code it carries: only for a file whose origin you
    trust, stated by ``trust_checkpoint=True``. A file :func:`safe_load` already opens is re-saved as is.
    ``new`` is written atomically (it may be ``old``). Returns ``new``.

    Raises:
        PermissionError: ``trust_checkpoint`` is not set and the file needs full pickle.
        TypeError: the file holds an object :func:`to_plain` cannot make plain (named).
    """
    old, new = Path(old), Path(new)
    try:
        state = safe_load(old)
    except UnsafeCheckpointError:
        if not trust_checkpoint:
            raise PermissionError(
                f"{old} needs full pickle, which runs any code the file carries; convert it only if you trust "
                f"where it came from, and say so: {CONVERT_COMMAND.format(old=old, new=new)} (Python: "
                "convert_checkpoint(old, new, trust_checkpoint=True))") from None
        state = torch.load(old, map_location="cpu", weights_only=False)  # the user's explicit opt-in, only here
    atomic_save(state, new)  # atomic_save makes it plain (to_plain)
    safe_load(new)
    return new


def replace_dir(src, dest) -> Path:
    """Move folder ``src`` onto ``dest`` (same file system). An existing ``dest`` is renamed aside first and
    deleted only after ``src`` took its place, so a process killed on the way leaves one of the two whole."""
    src, dest = Path(src), Path(dest)
    trash = dest.with_name(f".{dest.name}.trash-{uuid.uuid4().hex}")
    if dest.exists():
        dest.rename(trash)
    src.rename(dest)
    shutil.rmtree(trash, ignore_errors=True)
    return dest
