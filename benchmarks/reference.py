"""Reference implementations the benchmarks (and the equality tests) compare against.

* :class:`DenseReferenceGenerator` -- the same model (it shares the parameters
  of a :class:`~torchrl_lpt.modules.TrajectoryGenerator`) computed the
  straightforward way: a dense ``[2T, 2T]`` masked attention in every layer
  (O(T^2) time and memory), every token through every layer, no reuse between
  calls. It has the generator's ``log_prob`` interface, so ``LPTLoss`` can
  train it.
* :func:`full_history_action` -- the official evaluation loop's way to act:
  batch 1, the whole episode so far through the model at every step.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_lpt.modules import TrajectoryGenerator, sliding_window_mask

__all__ = ["DenseReferenceGenerator", "full_history_action"]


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

    def _check(self, observation, action):
        self.generator._check(observation, action)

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
        for block in g.blocks:
            attn = block.attn
            nh = attn.n_heads
            q, k, v = (t.view(B, 2 * T, nh, -1).transpose(1, 2) for t in attn.qkv(block.ln1(x)).chunk(3, -1))
            mask = sliding_window_mask(2 * T, attn.window, x.device)  # dense [2T, 2T]
            if self.attention == "sdpa":
                y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
            else:
                scores = (q @ k.transpose(-1, -2)) / q.shape[-1] ** 0.5  # (B, nh, 2T, 2T)
                y = torch.softmax(scores.masked_fill(~mask, float("-inf")), -1) @ v
            y = y.transpose(1, 2).reshape(B, 2 * T, -1)
            x = x + attn.drop(attn.proj(y))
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
