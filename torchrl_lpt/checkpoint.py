"""Checkpoint files: written atomically, read with errors that name the file, loaded into a model.

A checkpoint (``torch.save`` of a dict, written to ``PATH.tmp``, flushed to disk, then
``os.replace``-d onto ``PATH``, so a process killed mid-write leaves the previous one intact) holds
``model`` (the loss state dict), ``optimizer``, ``scheduler``, ``step``, ``chains``
(the buffer's ``z0_chain`` ``[n_traj, *latent_shape]`` and ``z0_chain_valid`` ``[n_traj]``),
``spec`` (observation / action spec of the data, :func:`~torchrl_lpt.factory.dataset_spec`),
``config`` and the RNG state; a data-parallel run adds ``extra["world_size"]`` and
``extra["rng_ranks"]``.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from .config import LPTConfig
from .factory import MODEL_FIELDS, build_loss
from .objectives import LPTLoss

__all__ = [
    "CHECKPOINT_VERSION",
    "atomic_save",
    "save_checkpoint",
    "read_checkpoint",
    "check_spec",
    "check_architecture",
    "load_checkpoint",
]

CHECKPOINT_VERSION = 1
# What load_checkpoint needs, and what resuming needs on top.
_MODEL_KEYS = ("model", "spec", "config", "step")
_RESUME_KEYS = ("optimizer", "scheduler", "chains", "rng")


def save_checkpoint(path, *, loss, optimizer, scheduler, step: int, chains: dict, spec: dict, cfg: LPTConfig,
                    extra: dict | None = None) -> Path:
    """Write a checkpoint atomically: ``PATH.tmp`` first, then ``os.replace`` onto ``PATH``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "version": CHECKPOINT_VERSION,
        "model": loss.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "step": int(step),
        "chains": chains,
        "spec": spec,
        "config": cfg.to_dict(),
        "rng": torch.get_rng_state(),
        "extra": extra or {},
    }
    return atomic_save(state, path)


def atomic_save(obj, path) -> Path:
    """``torch.save`` to ``PATH.tmp``, flush it to disk, then ``os.replace`` it onto ``PATH``.

    A process killed at any point (even ``kill -9``) leaves either the previous ``PATH``
    or the new one, never half a file; a stale ``PATH.tmp`` is overwritten by the next save.
    """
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


def read_checkpoint(path, *, resume: bool = False) -> dict:
    """The raw state of a checkpoint file, checked: ``ValueError`` naming the file if it is cut
    short, not a torch file, or not a torchrl_lpt checkpoint (``resume``: one that can be continued)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a cut zip archive, a pickle of something else, ...: torch raises many kinds
        reason = str(err).strip().splitlines()[0].split(". ")[0] if str(err).strip() else type(err).__name__
        raise ValueError(
            f"checkpoint {path} cannot be read ({reason}): the file is truncated or not a torch checkpoint "
            f"({path.stat().st_size} bytes). Our own writes never leave a cut file (they go through "
            f"{path.name}.tmp), so it was copied or replaced partially; delete it to start over."
        ) from None
    needed = _MODEL_KEYS + (_RESUME_KEYS if resume else ())
    missing = [k for k in needed if not isinstance(state, dict) or state.get(k) is None]
    if missing:
        what = f"a dict with keys {sorted(state)}" if isinstance(state, dict) else f"a {type(state).__name__}"
        raise ValueError(f"{path} is not a torchrl_lpt {'training ' if resume else ''}checkpoint: it lacks "
                         f"{missing} (it holds {what}); expected the output of save_checkpoint / train()")
    if state.get("version", CHECKPOINT_VERSION) > CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint {path} has format version {state['version']}; this torchrl_lpt reads "
                         f"version {CHECKPOINT_VERSION} and older")
    return state


def check_spec(saved: dict, current: dict, where: str = "checkpoint") -> None:
    """Raise ``ValueError`` if the data ``current`` does not match the data a checkpoint was trained on."""
    diffs = [f"{k}: {where} has {saved.get(k)!r}, the dataset has {current.get(k)!r}"
             for k in ("obs_dim", "action_dim", "discrete", "n_traj") if saved.get(k) != current.get(k)]
    if diffs:
        raise ValueError(f"{where} was trained on data with another observation/action spec "
                         f"(trained on {saved.get('source')!r}, given {current.get('source')!r}): "
                         + "; ".join(diffs))


def load_checkpoint(path, spec: dict | None = None) -> tuple[LPTLoss, LPTConfig, dict]:
    """Rebuild the model of a checkpoint. Returns ``(loss_module, config, raw_state)``.

    Args:
        spec: when given (:func:`dataset_spec` of the data at hand), it must match the checkpoint's.
    """
    path = Path(path)
    state = read_checkpoint(path)
    if spec is not None:
        check_spec(state["spec"], spec, where=f"checkpoint {path}")
    cfg = LPTConfig.from_dict(state["config"])
    loss = build_loss(state["spec"], cfg)
    loss.load_state_dict(state["model"])
    return loss, cfg, state


def _norm(v):
    return tuple(v) if isinstance(v, (list, tuple)) else v


def _override(value) -> str:
    """A saved config value as the example's ``key=value`` override text (lists/tuples comma-joined)."""
    return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def check_architecture(saved_config: dict, cfg: LPTConfig, where: str = "checkpoint") -> None:
    """Raise ``ValueError`` if ``cfg`` shapes the parameters otherwise than the config a checkpoint saved
    (the fields of :data:`~torchrl_lpt.factory.MODEL_FIELDS`)."""
    differ = [k for k in MODEL_FIELDS if k in saved_config and _norm(saved_config[k]) != _norm(getattr(cfg, k))]
    if differ:
        arch = [f"{k}: checkpoint {saved_config[k]!r}, config {getattr(cfg, k)!r}" for k in differ]
        keep = " ".join(f"{k}={_override(saved_config[k])}" for k in differ)
        raise ValueError(f"{where} has another model architecture than the config: " + "; ".join(arch)
                         + f" (to continue it, override the config with the checkpoint's: {keep})")
