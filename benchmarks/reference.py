"""Reference implementations the benchmarks (and the equality tests) compare against.

* :class:`DenseReferenceGenerator` -- the same model (it shares the parameters
  of a :class:`~torchrl_lpt.modules.TrajectoryGenerator`) computed the
  straightforward way: a dense ``[2T, 2T]`` masked attention in every layer
  (O(T^2) time and memory), every token through every layer, no reuse between
  calls. It has the generator's ``log_prob`` interface, so ``LPTLoss`` can
  train it.
* :func:`full_history_action` -- the official evaluation loop's way to act:
  batch 1, the whole episode so far through the model at every step.
* What the hand-written backwards replace, for :mod:`benchmarks.bench_kernels`
  (:func:`swapped_kernels` puts them in the model): the blocked window attention
  differentiated by autograd (:func:`blocked_attention_autograd`) or computed by
  ``F.scaled_dot_product_attention`` on the blocks (:func:`blocked_attention_sdpa`),
  and ATen's ``F.mish`` for the UNet prior's Mish.
"""
from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_lpt.modules import TrajectoryGenerator, sliding_window_mask

__all__ = ["DenseReferenceGenerator", "full_history_action", "blocked_attention_autograd", "blocked_attention_sdpa",
           "swapped_kernels"]


class DenseReferenceGenerator(nn.Module):
    """``p_beta`` of ``generator`` with dense masked attention; same outputs, O(T^2) cost.

    Args:
        generator: the :class:`TrajectoryGenerator` whose parameters (and windows) are used.
        attention: ``"sdpa"`` -- ``F.scaled_dot_product_attention`` with the dense boolean mask
            (PyTorch's fused CPU kernel: O(T^2) time, scores never materialised); ``"explicit"`` --
            the textbook ``softmax(masked(q k^T / sqrt(d))) v`` with the ``[B, 2T, 2T]`` scores in
            memory, as the official code computes it.
    """

    def __init__(self, generator: TrajectoryGenerator, attention: str = "sdpa"):
        super().__init__()
        if attention not in ("sdpa", "explicit"):
            raise ValueError(f"attention must be 'sdpa' or 'explicit', got {attention!r}")
        self.generator, self.attention = generator, attention
        self.latent_shape = generator.latent_shape
        self.obs_dim, self.action_dim = generator.obs_dim, generator.action_dim

    def validate_inputs(self, observation, action):
        self.generator.validate_inputs(observation, action)

    def forward(self, observation, action, z, timestep=None):
        g = self.generator
        B, T, _ = observation.shape
        if timestep is None:
            timestep = torch.arange(T, device=observation.device)
        t_emb = g.embed_timestep(timestep.clamp(max=g.max_timestep - 1))
        s = g.embed_state((observation - g.obs_loc) / g.obs_scale) + t_emb
        a = g.embed_action(action) + t_emb
        x = g.drop(g.ln_in(torch.stack([s, a], dim=2).reshape(B, 2 * T, -1)))  # (B, 2T, h)
        zt = g.embed_latent(z) + g.latent_pos
        for block in g.blocks:  # the block's math written out, every token through every layer
            attn = block.attn
            q, k, v = attn.project(block.ln1(x))  # (B, nh, 2T, hd)
            mask = sliding_window_mask(2 * T, attn.window, x.device)  # dense [2T, 2T]
            if self.attention == "sdpa":
                y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
            else:
                scores = (q @ k.transpose(-1, -2)) / q.shape[-1] ** 0.5  # (B, nh, 2T, 2T)
                y = torch.softmax(scores.masked_fill(~mask, float("-inf")), -1) @ v
            x = x + attn.out(y)
            x = x + block.cross(block.ln2(x), zt)
            x = x + block.mlp(block.ln3(x))
        return g.action_output(x[:, 0::2])

    def step_log_prob(self, pred, action, mask=None, action_mask=None):
        return self.generator.step_log_prob(pred, action, mask, action_mask)

    def log_prob(self, observation, action, z, mask=None, action_mask=None):
        return self.step_log_prob(self(observation, action, z), action, mask, action_mask).sum(-1)


@torch.no_grad()
def full_history_action(generator: nn.Module, observation: torch.Tensor, action: torch.Tensor,
                        z: torch.Tensor) -> torch.Tensor:
    """Action at the last step of ``observation`` ``[1, t, obs_dim]`` from the whole history (batch 1).

    ``action`` ``[1, t, action_dim]`` holds the past actions (its last row is unused).
    """
    return generator(observation, action, z)[:, -1]


# ------------------------------------------------------------------ what the hand-written backwards replace
def _window_allowed(window: int, query_step: int, device) -> torch.Tensor:
    """``[2w / query_step, 4w]`` bool: a query block against its (previous, own) key blocks, by the window rule."""
    blk = 2 * window
    q = torch.arange(0, blk, query_step, device=device)[:, None]
    k = torch.arange(2 * blk, device=device)[None, :] - blk  # own block at 0
    return (k <= q) & (torch.div(k, 2, rounding_mode="floor") > q // 2 - window)


def blocked_attention_autograd(q, k, v, window: int, state_queries: bool = False) -> torch.Tensor:
    """:func:`~torchrl_lpt.modules.attention.sliding_window_attention`'s blocked forward (same padding,
    strided views, one head at a time) as plain differentiable ops: autograd writes the backward."""
    B, nh, L, hd = q.shape
    blk, step = 2 * window, 2 if state_queries else 1
    nb = -(-L // blk)
    bias = torch.zeros(blk // step, 2 * blk, dtype=q.dtype, device=q.device)
    bias.masked_fill_(~_window_allowed(window, step, q.device), float("-inf"))
    rows = [F.pad(t.transpose(0, 1), (0, 0, blk, nb * blk - L)).reshape(nh, -1, hd) for t in (q, k, v)]
    nwin = rows[0].shape[1] // blk - 1
    heads = []
    for head in range(nh):
        qh, kh, vh = (r[head] for r in rows)
        qb = qh[blk:].view(nwin, blk, hd)[:, ::step]
        kb, vb = (t.unfold(0, 2 * blk, blk).transpose(1, 2) for t in (kh, vh))
        s = torch.baddbmm(bias, qb, kb.transpose(1, 2), alpha=1 / math.sqrt(hd))
        s[:: nb + 1, :, :blk] = float("-inf")  # first real block of each sequence: no previous block
        heads.append(torch.bmm(torch.softmax(s, -1), vb))
    out = F.pad(torch.stack(heads), (0, 0, 0, 0, 1, 0)).view(nh, B, -1, hd)  # the first block: no window
    return out[:, :, blk // step: blk // step + -(-L // step)].transpose(0, 1)


def blocked_attention_sdpa(q, k, v, window: int, state_queries: bool = False) -> torch.Tensor:
    """The same blocks through ``F.scaled_dot_product_attention`` (a library kernel, its own backward):
    each query block against its (previous, own) key blocks, ``[B nb, nh, 2w, hd]`` x ``[B nb, nh, 4w, hd]``."""
    B, nh, L, hd = q.shape
    blk, step = 2 * window, 2 if state_queries else 1
    nb = -(-L // blk)
    kw, vw = (F.pad(t, (0, 0, blk, nb * blk - L)).unfold(2, 2 * blk, blk).permute(0, 2, 1, 4, 3)
              .reshape(B * nb, nh, 2 * blk, hd) for t in (k, v))
    qb = F.pad(q, (0, 0, 0, nb * blk - L)).view(B, nh, nb, blk, hd)[:, :, :, ::step]
    qb = qb.transpose(1, 2).reshape(B * nb, nh, blk // step, hd)
    allowed = _window_allowed(window, step, q.device).expand(nb, -1, -1).clone()
    allowed[0, :, :blk] = False  # the first block has no previous block
    mask = allowed.expand(B, -1, -1, -1).reshape(B * nb, 1, blk // step, 2 * blk)
    y = F.scaled_dot_product_attention(qb, kw, vw, attn_mask=mask)  # (B nb, nh, 2w / step, hd)
    y = y.view(B, nb, nh, -1, hd).transpose(1, 2).reshape(B, nh, -1, hd)
    return y[:, :, : -(-L // step)]


ATTENTION_KERNELS = {"autograd": blocked_attention_autograd, "sdpa-blocks": blocked_attention_sdpa}


@contextlib.contextmanager
def swapped_kernels(attention: str | None = None, mish: str | None = None):
    """The package's models with another blocked attention kernel (a key of :data:`ATTENTION_KERNELS`)
    and / or ATen's Mish in the UNet prior (``mish="aten"``), for as long as the context lasts."""
    import torchrl_lpt.modules.generator as generator_module
    import torchrl_lpt.modules.prior as prior_module

    swaps = []
    if attention is not None:
        swaps.append((generator_module, "sliding_window_attention", ATTENTION_KERNELS[attention]))
    if mish is not None:
        if mish != "aten":
            raise ValueError(f"mish must be 'aten' or None, got {mish!r}")
        swaps.append((prior_module, "mish", F.mish))
    saved = [(module, name, getattr(module, name)) for module, name, _ in swaps]
    try:
        for module, name, fn in swaps:
            setattr(module, name, fn)
        yield
    finally:
        for module, name, fn in saved:
            setattr(module, name, fn)
