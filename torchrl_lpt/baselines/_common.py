"""Parts the baselines share: config overrides, observation normalisation, MLPs, dataset checks, the training loop."""
from __future__ import annotations

from dataclasses import fields
from typing import Callable

import torch
from torch import nn

__all__ = ["config_from", "ObsNormalizer", "mlp", "require_continuous", "check_steps", "LossLog", "run_steps"]


def config_from(cls, base: dict | None = None, overrides=()):
    """A ``cls`` config dataclass from ``base`` fields and ``["key=value", ...]`` overrides (command-line style).

    Raises:
        KeyError: an unknown field (the message lists the known ones).
        ValueError: an override without ``=``, a value of the wrong type, or one the
            config's own check refuses.
    """
    from torchrl_lpt.config import parse_overrides

    name = cls.__name__
    hints = {f.name for f in fields(cls)}
    kw = dict(base or {}) | parse_overrides(cls, overrides)
    unknown = sorted(set(kw) - set(hints))
    if unknown:
        raise KeyError(f"unknown {name} field(s) {unknown}; known fields: {sorted(hints)}")
    return cls(**kw)


class ObsNormalizer(nn.Module):
    """``(observation - loc) / scale`` with the dataset's statistics kept as buffers (so checkpoints carry them).

    Shapes: ``loc``, ``scale`` ``[obs_dim]``; input ``[..., obs_dim]``.
    """

    def __init__(self, loc, scale):
        super().__init__()
        self.register_buffer("loc", torch.as_tensor(loc, dtype=torch.float32).clone())
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32).clone())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return (observation - self.loc) / self.scale


def mlp(in_features: int, out_features: int, hidden: int, n_layers: int) -> nn.Module:
    """TorchRL's ``MLP``: ``n_layers`` hidden ReLU layers of width ``hidden``, a linear output."""
    from torchrl.modules import MLP

    return MLP(in_features=in_features, out_features=out_features, num_cells=[hidden] * n_layers,
               activation_class=nn.ReLU)


def require_continuous(dataset, who: str, bound: float = 1.0) -> None:
    """Refuse discrete data, and actions outside ``[-bound, bound]`` (what a tanh-squashed actor can emit)."""
    if dataset.discrete:
        raise ValueError(f"{who} needs continuous actions; {dataset.metadata.get('source')!r} has "
                         f"{dataset.n_actions} discrete actions")
    action = dataset.data["action"][dataset.data["mask"]]
    lo, hi = float(action.min()), float(action.max())
    if lo < -bound - 1e-6 or hi > bound + 1e-6:
        raise ValueError(f"{who}: the data's actions span [{lo:.3g}, {hi:.3g}], outside the actor's bound "
                         f"[-{bound:g}, {bound:g}]; rescale the actions (or set action_bound where the config has it)")


def check_steps(steps) -> int:
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return steps


class LossLog:
    """Running means of training terms, written every ``log_every`` steps (and at the last) to
    ``history`` (``{"step", key: mean}`` rows), the TorchRL ``logger`` and the tqdm ``bar``'s postfix.

    Terms are accumulated as detached float64 tensors: one host sync per log row, not per step.

    Args:
        postfix: bar label -> the term it shows (e.g. ``{"loss": "train/dt_loss"}``), formatted ``fmt``.
    """

    def __init__(self, total: int, log_every: int, bar, logger=None, *, postfix: dict, fmt: str = ".4f"):
        self.total, self.log_every, self.bar, self.logger = total, log_every, bar, logger
        self.postfix, self.fmt = postfix, fmt
        self.history: list[dict] = []
        self._sums: dict = {}
        self._n = 0

    def add(self, step: int, terms: dict) -> None:
        """Record the terms (``key -> scalar tensor``) of 0-based ``step``."""
        for key, value in terms.items():
            self._sums[key] = self._sums.get(key, 0.0) + value.detach().double()
        self._n += 1
        done = step + 1
        if done % self.log_every == 0 or done == self.total:
            row = {"step": done, **{key: float(total) / self._n for key, total in self._sums.items()}}
            self.history.append(row)
            if self.logger is not None:
                for key, value in row.items():
                    if key != "step":
                        self.logger.log_scalar(key, value, step=done)
            self.bar.set_postfix({label: f"{row.get(key, float('nan')):{self.fmt}}"
                                  for label, key in self.postfix.items()})
            self._sums, self._n = {}, 0


def run_steps(name: str, total: int, step_loss: Callable[[int], tuple], optimizer: torch.optim.Optimizer,
              module: nn.Module, *, postfix: dict, fmt: str = ".4f", grad_clip: float | None = None,
              scheduler=None, after_step: Callable[[], None] | None = None, logger=None, log_every: int = 100,
              progress: bool = True, callback: Callable[[int], bool] | None = None) -> list[dict]:
    """The training loop every baseline shares (BC, DT, CQL, IQL); returns the history (:class:`LossLog`).

    Each of the ``total`` steps: ``loss, terms = step_loss(step)`` (the batch is drawn there), a
    gradient step on ``loss`` (``module``'s gradient norm clipped to ``grad_clip`` if given), the
    ``scheduler`` step, ``after_step()`` (e.g. a target-network update), and the ``terms`` logged.
    ``module`` is in train mode during the loop, in eval mode after.
    """
    from tqdm.auto import tqdm

    bar = tqdm(range(total), desc=name, disable=not progress, smoothing=0.05)
    log = LossLog(total, log_every, bar, logger, postfix=postfix, fmt=fmt)
    module.train()
    for step in bar:
        loss, terms = step_loss(step)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip is not None:
            nn.utils.clip_grad_norm_(module.parameters(), grad_clip)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        if after_step is not None:
            after_step()
        log.add(step, terms)
        if callback is not None:
            stop = callback(step + 1)
            module.train()
            if stop:
                break
    bar.close()
    module.eval()
    return log.history
