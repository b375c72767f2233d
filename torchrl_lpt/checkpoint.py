"""Checkpoint files: written atomically, read with errors that name the file, loaded into a model.

A checkpoint (``torch.save`` of a dict, written to ``PATH.tmp``, flushed to disk, then
``os.replace``-d onto ``PATH``, so a process killed mid-write leaves the previous one intact) holds
``model`` (the loss state dict), ``optimizer``, ``scheduler``, ``step``, ``chains``
(the buffer's ``z0_chain`` ``[n_traj, *latent_shape]`` and ``z0_chain_valid`` ``[n_traj]``),
``spec`` (observation / action spec of the data, :func:`~torchrl_lpt.factory.dataset_spec`),
``config`` and the RNG state; a data-parallel run adds ``extra["world_size"]`` and
``extra["rng_ranks"]``.

All of it is tensors and plain data, read back with ``torch.load(weights_only=True)``
(:func:`~torchrl_lpt.serialization.safe_load`), so opening a checkpoint someone shares runs no code.
A file that needs full pickle (an older version's) is refused; ``python -m torchrl_lpt.checkpoint
convert OLD NEW --trust-checkpoint`` re-saves it in the safe format.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from .config import LPTConfig
from .factory import MODEL_FIELDS, build_loss
from .objectives import LPTLoss
from .serialization import UnsafeCheckpointError, atomic_save, convert_checkpoint, safe_load

__all__ = [
    "CHECKPOINT_VERSION",
    "atomic_save",
    "safe_load",
    "UnsafeCheckpointError",
    "convert_checkpoint",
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


def read_checkpoint(path, *, resume: bool = False) -> dict:
    """The raw state of a checkpoint file, checked: ``ValueError`` naming the file if it is cut
    short, not a torch file, or not a torchrl_lpt checkpoint (``resume``: one that can be continued);
    :class:`~torchrl_lpt.serialization.UnsafeCheckpointError` (a ``ValueError``) if it needs full pickle,
    which is never used to open it."""
    path = Path(path)
    state = safe_load(path)  # no code runs: tensors and plain data only (UnsafeCheckpointError otherwise)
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


def main(argv=None) -> int:
    """``python -m torchrl_lpt.checkpoint convert OLD NEW --trust-checkpoint``: re-save a checkpoint that needs
    full pickle (written by an older torchrl_lpt) as tensors and plain data, which any version opens safely."""
    p = argparse.ArgumentParser(prog="python -m torchrl_lpt.checkpoint",
                                description="Checkpoint files: convert one written by an older version to the safe "
                                            "format (tensors and plain data, opened without running code)")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("convert", help="re-save OLD (an LPT / DT / SAC checkpoint that needs full pickle) as NEW")
    c.add_argument("old", help="the file to convert")
    c.add_argument("new", help="where the safe copy goes (may be OLD itself: written atomically)")
    c.add_argument("--trust-checkpoint", action="store_true",
                   help="I trust where OLD came from: unpickling it in full runs any code it carries")
    args = p.parse_args(argv)
    try:
        new = convert_checkpoint(args.old, args.new, trust_checkpoint=args.trust_checkpoint)
    except (FileNotFoundError, PermissionError, TypeError, ValueError) as err:
        print(f"error: {err.args[0] if err.args else err}", file=sys.stderr)
        return 2
    print(f"wrote {new}: tensors and plain data only, opened with torch.load(weights_only=True)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
