"""Parts the baselines share: config overrides, observation normalisation, MLPs, dataset checks."""
from __future__ import annotations

from dataclasses import fields

import torch
from torch import nn

__all__ = ["config_from", "ObsNormalizer", "mlp", "require_continuous", "check_steps", "LossLog"]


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
    """Running mean of a training loss, written every ``log_every`` steps (and at the last) to
    ``history`` (``{"step", key}`` rows), the TorchRL ``logger`` and the tqdm ``bar``.

    The loss is accumulated as a detached tensor: one host sync per log row, not per step.
    """

    def __init__(self, key: str, total: int, log_every: int, bar, logger=None):
        self.key, self.total, self.log_every, self.bar, self.logger = key, total, log_every, bar, logger
        self.history: list[dict] = []
        self._sum, self._n = 0.0, 0

    def add(self, step: int, loss: torch.Tensor) -> None:
        """Record the loss of 0-based ``step``."""
        self._sum, self._n = self._sum + loss.detach(), self._n + 1
        done = step + 1
        if done % self.log_every == 0 or done == self.total:
            mean = float(self._sum) / self._n
            self.history.append({"step": done, self.key: mean})
            if self.logger is not None:
                self.logger.log_scalar(self.key, mean, step=done)
            self.bar.set_postfix(loss=f"{mean:.4f}")
            self._sum, self._n = 0.0, 0
