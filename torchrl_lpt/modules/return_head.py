"""Return head ``p_gamma(y | z) = N(r_gamma(z), sigma^2)``.

``r_gamma`` is a small MLP over the flattened ``z``. It works on the normalised
return ``(y - return_loc) / return_scale``; ``sigma`` is in those normalised
units. The normalisation lives here (as buffers) and nowhere else.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

__all__ = ["ReturnHead", "make_return_head"]


class ReturnHead(nn.Module):
    """Args:
        latent_shape: ``(n_z, d_z)``.

    Keyword Args:
        hidden: MLP width. sigma: standard deviation of ``p_gamma`` (normalised units).
        return_loc, return_scale: return normalisation.
    """

    def __init__(
        self,
        latent_shape: Sequence[int],
        *,
        hidden: int = 128,
        sigma: float = 1.0,
        return_loc: float = 0.0,
        return_scale: float = 1.0,
    ):
        super().__init__()
        if sigma <= 0 or return_scale <= 0:
            raise ValueError(f"sigma and return_scale must be > 0, got {sigma}, {return_scale}")
        self.sigma = float(sigma)
        self.register_buffer("return_loc", torch.tensor(float(return_loc)))
        self.register_buffer("return_scale", torch.tensor(float(return_scale)))
        n = latent_shape[0] * latent_shape[1]
        self.net = nn.Sequential(nn.Linear(n, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def normalize(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.return_loc) / self.return_scale

    def predict_normalized(self, z: torch.Tensor) -> torch.Tensor:
        """``[B, n_z, d_z] -> [B]`` predicted normalised return ``r_gamma(z)``."""
        return self.net(z.flatten(-2)).squeeze(-1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Predicted return in the data's units, ``[B]``."""
        return self.return_loc + self.return_scale * self.predict_normalized(z)

    def log_prob(self, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``log N(normalize(y); r_gamma(z), sigma^2)``, ``[B]``."""
        return self._gaussian(self.normalize(y) - self.predict_normalized(z))

    def prediction_log_prob(self, return_pred: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The same likelihood from this head's output ``return_pred`` ``[B]`` (data units), ``[B]``.

        What :class:`~torchrl_lpt.LPTLoss` and planning call after running the head by keys
        (``z -> return_pred``), so that modules in front of the head take part.
        """
        return self._gaussian(self.normalize(y) - self.normalize(return_pred))

    def _gaussian(self, diff: torch.Tensor) -> torch.Tensor:
        err = diff / self.sigma
        return -0.5 * err.pow(2) - math.log(self.sigma) - 0.5 * math.log(2 * math.pi)


def make_return_head(
    latent_shape: Sequence[int], *, in_key: str = "z", out_key: str = "return_pred", **kwargs
) -> TensorDictModule:
    """:class:`ReturnHead` as a ``TensorDictModule`` ``z -> return_pred``."""
    return TensorDictModule(ReturnHead(latent_shape, **kwargs), in_keys=[in_key], out_keys=[out_key])
