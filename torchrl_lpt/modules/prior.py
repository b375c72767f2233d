"""Prior transform ``z = U_alpha(z0)``, ``z0 ~ N(0, I)``.

Three interchangeable choices, all ``[B, n_z, d_z] -> [B, n_z, d_z]``:

* :class:`UNetPrior` — the paper's UNet-1D over the flattened latent (appendix:
  base dim 16, multipliers (1, 2, 4, 8)). It is residual, ``z = z0 + f(z0)``, with
  the last convolution zero-initialised, so an untrained prior is the identity.
* :class:`MLPPrior` — a residual MLP over the flattened latent.
* ``nn.Identity`` — the paper's "w/o UNet" ablation (``z = z0``).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

__all__ = ["UNetPrior", "MLPPrior", "make_prior", "mish"]


class _Mish(torch.autograd.Function):
    """``x * tanh(softplus(x))`` with its derivative computed in the forward pass.

    Same values and gradients as ``F.mish`` to float rounding, and faster on CPU
    (ATen's mish kernel evaluates log1p/tanh elementwise; here it is one sigmoid
    and a few vectorised arithmetic passes). With ``s = sigmoid(-x)`` and
    ``r = 1 / (1 + s^2)``: ``t = tanh(softplus(x)) = (1 - s^2) / (1 + s^2) = 2 r - 1``
    (finite for any ``x``), ``1 - t^2 = 4 (r s)^2`` and
    ``mish'(x) = t + x sigmoid(x) (1 - t^2)``.

    When a gradient is needed the forward also forms ``mish'(x)`` (from the
    sigmoid it already has) and saves only that tensor: the backward is a single
    multiply. Against saving ``x`` and ``t`` and recomputing a sigmoid in the
    backward this halves the memory autograd keeps per Mish and takes the
    backward from ~7 passes over (by then cache-cold) activations to one. Against
    ``F.mish`` (``python -m benchmarks.bench_kernels``, two runs, 1 thread), planning
    16 envs (20 Langevin steps through the UNet) takes 1.40-1.47x the CPU time with
    ``F.mish`` for the hopper latent ``(4, 128)`` and 1.06-1.10x for the small profile's
    ``(4, 16)``; in a training step, where the prior is a small part, the two are
    within noise (0.94-1.08x): it is kept for planning. Measured again side by side (one process,
    alternating, 1 thread, a loaded machine; 2026-12-21): planning 16 envs 1.46x the CPU time with
    ``F.mish`` (1.25-1.66x per round), a hopper training step (batch 4, T = 1000) 0.93x (0.82-1.03x,
    noise). Not twice
    differentiable (nothing in the package needs that). Its equality tests are in
    ``tests/core/test_fastpaths.py``.
    """

    @staticmethod
    def forward(ctx, x):
        sig = torch.sigmoid(x)
        s = torch.rsub(sig, 1)  # sigmoid(-x)
        r = torch.square(s).add_(1).reciprocal_()  # 1 / (1 + s^2)
        need_grad = ctx.needs_input_grad[0]
        if need_grad:
            q = s.mul_(r).square_()  # (r s)^2 = (1 - t^2) / 4
        t = r.mul_(2).sub_(1)  # tanh(softplus(x))
        y = x * t
        if need_grad:
            ctx.save_for_backward(torch.addcmul(t, sig.mul_(x), q, value=4))  # mish'(x)
        return y

    @staticmethod
    def backward(ctx, grad):
        (dmish,) = ctx.saved_tensors
        return grad * dmish


def mish(x: torch.Tensor) -> torch.Tensor:
    """``x * tanh(softplus(x))``, equal to ``F.mish`` (values and gradients), any shape; its backward
    keeps one tensor instead of aten's recompute (the UNet prior's activations)."""
    return _Mish.apply(x)


class _ResBlock1d(nn.Module):
    def __init__(self, c_in: int, c_out: int, groups: int = 8):
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, c_out, 3, padding=1)
        self.norm1 = nn.GroupNorm(min(groups, c_out), c_out)
        self.conv2 = nn.Conv1d(c_out, c_out, 3, padding=1)
        self.norm2 = nn.GroupNorm(min(groups, c_out), c_out)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x):
        h = mish(self.norm1(self.conv1(x)))
        h = mish(self.norm2(self.conv2(h)))
        return h + self.skip(x)


class UNetPrior(nn.Module):
    """UNet-1D over the flattened latent, one input channel of length ``n_z * d_z``.

    Args:
        latent_shape: ``(n_z, d_z)``.
        dim: base channel count. dim_mults: channel multiplier per resolution;
            the length is halved between resolutions (and padded to a multiple
            of ``2 ** (len(dim_mults) - 1)`` first).
    """

    def __init__(self, latent_shape: Sequence[int], dim: int = 16, dim_mults: Sequence[int] = (1, 2, 4, 8)):
        super().__init__()
        self.latent_shape = tuple(latent_shape)
        chans = [dim * m for m in dim_mults]
        self.stride = 2 ** (len(chans) - 1)
        self.inp = nn.Conv1d(1, dim, 7, padding=3)
        self.down = nn.ModuleList()
        c_prev = dim
        for i, c in enumerate(chans):
            last = i == len(chans) - 1
            self.down.append(nn.ModuleList([
                _ResBlock1d(c_prev, c), _ResBlock1d(c, c),
                nn.Identity() if last else nn.Conv1d(c, c, 4, stride=2, padding=1),
            ]))
            c_prev = c
        self.mid = _ResBlock1d(c_prev, c_prev)
        self.up = nn.ModuleList()
        for i, c in reversed(list(enumerate(chans))):
            first = i == 0
            self.up.append(nn.ModuleList([
                _ResBlock1d(c_prev + c, c), _ResBlock1d(c, c),
                nn.Identity() if first else nn.ConvTranspose1d(c, chans[i - 1], 4, stride=2, padding=1),
            ]))
            c_prev = c if first else chans[i - 1]
        self.out = nn.Conv1d(c_prev, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z0: torch.Tensor) -> torch.Tensor:
        shape = z0.shape
        x = z0.reshape(-1, 1, shape[-2] * shape[-1])  # (B, 1, n_z*d_z)
        n = x.shape[-1]
        pad = -n % self.stride
        h = self.inp(F.pad(x, (0, pad)))  # (B, dim, n + pad)
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h))
            skips.append(h)
            h = downsample(h)  # (B, c, len / 2)
        h = self.mid(h)
        for res1, res2, upsample in self.up:
            h = res2(res1(torch.cat([h, skips.pop()], dim=1)))
            h = upsample(h)  # (B, c_next, len * 2)
        return z0 + self.out(h)[..., :n].reshape(shape)


class MLPPrior(nn.Module):
    """Residual MLP ``z = z0 + f(flatten(z0))`` (zero-initialised last layer)."""

    def __init__(self, latent_shape: Sequence[int], hidden: int = 256, n_layers: int = 2):
        super().__init__()
        n = latent_shape[0] * latent_shape[1]
        layers, d = [], n
        for _ in range(n_layers):
            layers += [nn.Linear(d, hidden), nn.ReLU()]
            d = hidden
        last = nn.Linear(d, n)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.net = nn.Sequential(*layers, last)

    def forward(self, z0: torch.Tensor) -> torch.Tensor:
        return z0 + self.net(z0.flatten(-2)).view(z0.shape)


def make_prior(
    latent_shape: Sequence[int],
    kind: str = "unet",
    *,
    in_key: str = "z0",
    out_key: str = "z",
    **kwargs,
) -> TensorDictModule:
    """Prior ``U_alpha`` as a ``TensorDictModule`` ``z0 -> z``; ``kind`` in {"unet", "mlp", "identity"}."""
    if kind == "unet":
        net = UNetPrior(latent_shape, **kwargs)
    elif kind == "mlp":
        net = MLPPrior(latent_shape, **kwargs)
    elif kind == "identity":
        net = nn.Identity()
    else:
        raise ValueError(f"unknown prior kind {kind!r}; expected one of 'unet', 'mlp', 'identity'")
    return TensorDictModule(net, in_keys=[in_key], out_keys=[out_key])
