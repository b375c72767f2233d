"""The generator's fast paths that are not the KV step (:mod:`.cache`) or the attention kernels (:mod:`.attention`).

Each computes what :class:`~torchrl_lpt.modules.TrajectoryGenerator` computes, cheaper, and is pinned to it by an
equality test (``tests/core/test_fastpaths.py``):

* :func:`prefix_log_prob_fn` -- the likelihood of one trajectory at many plans ``z`` (the Langevin posterior),
  with what does not depend on ``z`` computed once: the token embeddings, the first block's self-attention and
  its cross-attention queries.
* :func:`conditioned` -- a block's ``z``-dependent half given precomputed cross-attention queries and plan
  keys/values (the prefix above, the KV step).
* :class:`MaskDropout` -- ``nn.Dropout`` without the call to ``F.dropout`` in eval mode (an acting step has ten)
  and with a 1-byte mask for the backward in CPU training.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["MaskDropout", "conditioned", "prefix_log_prob_fn"]


class _MaskDropoutFn(torch.autograd.Function):
    """``F.dropout(x, p, training=True)`` on the CPU, bit for bit (the same ``bernoulli_`` draw, the same
    values in the forward and the backward), keeping a bool mask for the backward where ATen's CPU dropout
    keeps its float one: 1 byte per element instead of 4 (at batch 16, T = 1000, 100 MB less of a
    training step's autograd graph, 943 -> 843 MB)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, p: float) -> torch.Tensor:
        noise = torch.empty_like(x).bernoulli_(1 - p)
        ctx.p = p
        ctx.save_for_backward(noise.bool())
        return x * noise.div_(1 - p)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (keep,) = ctx.saved_tensors
        return grad * keep.to(grad.dtype).div_(1 - ctx.p), None


class MaskDropout(nn.Dropout):
    """``nn.Dropout``: the identity in eval mode, :class:`_MaskDropoutFn` in CPU training with a gradient
    (CUDA's fused dropout keeps a bool mask already), ``nn.Dropout`` otherwise."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return x
        if x.is_cuda or self.inplace or not 0 < self.p < 1 or not torch.is_grad_enabled() or not x.requires_grad:
            return super().forward(x)
        return _MaskDropoutFn.apply(x, self.p)


def conditioned(block: nn.Module, x: torch.Tensor, query: torch.Tensor, latent_kv: torch.Tensor) -> torch.Tensor:
    """``x + cross(ln2(x), z)``, then ``+ mlp(ln3(x))``: the second half of a generator block, with the
    cross-attention's ``query`` ``(B, nh, L, hd)`` of ``ln2(x)`` and the plan's ``latent_kv`` ``(B, 2, n_z, h)``
    given. ``x`` ``(B, L, h) -> (B, L, h)``."""
    x = x + block.cross.attend(query, latent_kv)
    return x + block.mlp(block.ln3(x))


def prefix_log_prob_fn(generator: nn.Module, observation: torch.Tensor, action: torch.Tensor,
                       mask: torch.Tensor | None = None, action_mask: torch.Tensor | None = None):
    """``z -> generator.log_prob(observation, action, z, mask, action_mask)`` ``[B]``, the ``z``-independent
    prefix computed once. Exact only where nothing is redrawn or differentiated through the prefix: the
    generator in eval mode (no dropout) and no parameter needing a gradient
    (:meth:`~torchrl_lpt.modules.TrajectoryGenerator.log_prob_fn` checks)."""
    g = generator
    first, last = g.blocks[0], len(g.blocks) - 1
    x = g.embed_tokens(observation, action)  # (B, 2T, h)
    prefix = (x[:, 0::2] if last == 0 else x) + first.attn(first.ln1(x), state_only=last == 0)
    query = first.cross.query(first.ln2(prefix))  # (B, nh, L, hd)

    def log_prob(z: torch.Tensor) -> torch.Tensor:
        zt = g.embed_z(z)  # (B, n_z, h)
        x = conditioned(first, prefix, query, first.cross.latent_kv(zt))
        for i, block in enumerate(g.blocks[1:], start=1):
            x = block(x, zt, state_only=i == last)
        return g.step_log_prob(g.action_output(x), action, mask, action_mask).sum(-1)

    return log_prob
