"""Incremental acting: a per-env cache of every layer's keys and values.

Acting with :class:`~torchrl_lpt.modules.TrajectoryGenerator` one step at a
time, the only new tokens at step ``t`` are ``a_{t-1}`` (chosen at the previous
step) and ``s_t``. Everything a new token attends to in layer ``l`` lies in
that layer's window of ``w_l`` steps, i.e. at most ``2 w_l - 1`` tokens before
``a_{t-1}``. So :class:`TrajectoryKVCache` keeps, per env, the keys and values
of the last ``C = 2 max_l(w_l) - 1`` tokens of every layer and pushes just the
two new tokens through the network: O(C) work per step instead of the O(K)
window recompute (or the O(t) whole-history recompute of the official loop).

The result equals the full-trajectory forward (the training-time computation)
for any window configuration -- also when ``attention_window`` makes the
receptive field longer than ``context_length``.

The cache is plain per-env state, ``[N, n_layers, 2, C, hidden]`` (keys, values;
oldest token first), so it travels in the tensordict like any recurrent state
(``LPTActor`` registers it with its ``TensorDictPrimer``), next to the
cross-attention keys/values of the episode's plan ``z`` (:meth:`TrajectoryKVCache.latent_kv`,
computed once per episode). Which cached tokens
exist is derived from the step counter, so a fresh episode needs no zeroed
cache: tokens before step 0 are masked (their weight is exactly 0).

:func:`block_step` is one generator block on the newest tokens against cached keys and values: the block's
own projections and residual wiring, with dense attention under an explicit mask.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .fastpaths import conditioned
from .generator import TrajectoryGenerator

__all__ = ["TrajectoryKVCache", "RING_STEPS", "block_step"]

RING_STEPS = 64  # steps of spare slots in a reused cache's buffer: one copy of the cache every 64 steps


class TrajectoryKVCache:
    """Step function of a :class:`TrajectoryGenerator` over a per-env key/value cache.

    Args:
        generator: the model (not copied; its parameters are used as they are).
    """

    def __init__(self, generator: TrajectoryGenerator):
        self.generator = generator
        self.length = 2 * max(generator.attention_windows) - 1  # C cached tokens
        C = self.length
        # Query i in {a_{t-1}, s_t} sits at token 2t - 1 + i; cache slot j at 2t - 1 - C + j
        # (slots C, C + 1 are the two new tokens). The causal and window rules only
        # depend on (i, j) -- the absolute parity is fixed because 2t is even.
        q = torch.arange(2)[:, None] + C
        k = torch.arange(C + 2)[None, :]
        rel_q, rel_k = q - C - 1, k - C - 1  # token index minus 2t
        windows = torch.tensor(generator.attention_windows)[:, None, None]
        self._structure = (k <= q) & (
            torch.div(rel_k, 2, rounding_mode="floor") > torch.div(rel_q, 2, rounding_mode="floor") - windows
        )  # (n_layers, 2, C + 2)
        self._diagonal = (k == q)  # (2, C + 2): a query's own slot
        # from step (C + 1) / 2 on every slot holds a token of the episode: the mask is the structure alone
        self._steady_from = (C + 2) // 2
        self._steady = None  # its additive form (n_layers, 2, C + 2), made on first use (dtype, device)
        self._ring = None  # (buffer, offset) of the last cache returned with reuse=True

    def state_shape(self) -> tuple[int, ...]:
        """Per-env cache shape ``(n_layers, 2, C, hidden)``."""
        g = self.generator
        return (len(g.blocks), 2, self.length, g.ln_in.normalized_shape[0])

    def latent_shape(self) -> tuple[int, ...]:
        """Per-env shape of :meth:`latent_kv`, ``(n_layers, 2, n_z, hidden)``."""
        g = self.generator
        return (len(g.blocks), 2, g.latent_shape[0], g.ln_in.normalized_shape[0])

    def latent_kv(self, z: torch.Tensor) -> torch.Tensor:
        """Every layer's cross-attention keys/values of the plan ``z`` ``[N, n_z, d_z]``: ``[N, n_layers, 2, n_z, h]``.

        Fixed for an episode, so computed once when the plan is made.
        """
        zt = self.generator.embed_z(z)
        return torch.stack([block.cross.latent_kv(zt) for block in self.generator.blocks], dim=1)

    def step(
        self,
        observation: torch.Tensor,
        prev_action: torch.Tensor,
        step: torch.Tensor,
        cache: torch.Tensor,
        latent_kv: torch.Tensor,
        *,
        reuse: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict ``a_t`` for ``N`` envs and advance their caches.

        Args:
            observation: ``[N, obs_dim]`` raw ``s_t``.
            prev_action: ``[N, action_dim]`` ``a_{t-1}`` (ignored where ``step == 0``).
            step: ``[N]`` int, ``t`` (steps already taken in the episode).
            cache: ``[N, *state_shape()]`` from the previous step (anything finite at ``t = 0``).
            latent_kv: ``[N, *latent_shape()]``, :meth:`latent_kv` of the plan ``z = U_alpha(z0)``.

        Keyword Args:
            reuse: the caller passes back the cache this object returned last (and keeps no other
                one it returned): the new tokens are then written after it, into the same buffer,
                which holds :data:`RING_STEPS` steps of spare slots, instead of copying the cache into
                a new buffer every step (3 MB a step for 16 envs of the hopper model; once every
                ``RING_STEPS`` steps then). An earlier cache of the same buffer stays valid; passing
                one back with ``reuse=True`` is detected and takes the copy. ``LPTActor`` uses it for
                the cache it holds itself.

        Returns:
            ``(prediction [N, action_dim], new cache [N, *state_shape()])`` (the cache is a
            strided view into a larger buffer).
        """
        g = self.generator
        N, C = observation.shape[0], self.length
        t = step.reshape(N, 1)
        # the new tokens a_{t-1}, s_t are the middle two of the two-step window (s_{t-1}, a_{t-1}, s_t, a_t),
        # whose outer two are not needed (filled with s_t and a_{t-1})
        x = g.embed_tokens(observation[:, None].expand(N, 2, -1), prev_action[:, None].expand(N, 2, -1),
                           (t + torch.arange(-1, 1, device=t.device)).clamp_min(0))[:, 1:3]  # (N, 2, h)
        # slot j holds token 2t - 1 - C + j, which exists iff that index is >= 0; a query of a
        # token before the episode (a_{-1}) may see itself, so that no row is empty
        if self._structure.device != t.device:
            self._structure, self._diagonal = self._structure.to(t.device), self._diagonal.to(t.device)
        # an additive mask: SDPA converts a boolean one at every call (and then copies strided keys)
        if not t.is_cuda and bool((t >= self._steady_from).all()):  # (a host sync: CPU only)
            # past the episode's first steps: one mask for every env, made once (5 fewer ops a step)
            steady = self._steady
            if steady is None or steady.dtype != cache.dtype or steady.device != t.device:
                steady = torch.zeros(self._structure.shape, dtype=cache.dtype, device=t.device)
                self._steady = steady = steady.masked_fill_(~self._structure, float("-inf"))
            masks = steady.expand(N, *steady.shape)  # (N, n_layers, 2, C + 2), a view
        else:
            exists = torch.arange(C + 2, device=t.device) >= C + 1 - 2 * t  # (N, C + 2)
            allowed = self._structure & (exists[:, None, None, :] | self._diagonal)  # (N, n_layers, 2, C + 2)
            masks = torch.zeros(allowed.shape, dtype=cache.dtype, device=t.device).masked_fill_(~allowed,
                                                                                                  float("-inf"))
        kv = self._window(cache, reuse)  # (N, n_layers, 2, C + 2, h)
        last = len(g.blocks) - 1
        for layer, block in enumerate(g.blocks):
            # the last layer evaluates s_t only: a_{t-1} only had to leave its keys
            x = block_step(block, x, kv[:, layer], masks[:, layer], latent_kv[:, layer], last_only=layer == last)
        return g.action_output(x[:, 0]), kv[:, :, :, 2:]

    def _window(self, cache: torch.Tensor, reuse: bool) -> torch.Tensor:
        """The ``C + 2`` slots of this step, ``(N, n_layers, 2, C + 2, h)``: the ``C`` cached ones, then room for
        the two new tokens. The new cache is its last ``C`` slots (a view)."""
        C = self.length
        ring = self._ring if reuse else None
        if ring is not None:
            buffer, offset = ring
            # the cache returned last, and room after it: write on in place
            if (offset + C + 2 <= buffer.shape[3] and cache.shape == buffer.shape[:3] + (C,) + buffer.shape[4:]
                    and cache.stride() == buffer.stride() and cache.data_ptr() == buffer[:, :, :, offset].data_ptr()):
                self._ring = (buffer, offset + 2)
                return buffer[:, :, :, offset:offset + C + 2]
        spare = 2 * RING_STEPS if reuse else 0
        buffer = cache.new_empty(cache.shape[:3] + (C + 2 + spare,) + cache.shape[4:])
        buffer[:, :, :, :C] = cache
        self._ring = (buffer, 2) if reuse else None
        return buffer[:, :, :, :C + 2]


def block_step(block: nn.Module, x: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor, latent_kv: torch.Tensor,
               last_only: bool = False) -> torch.Tensor:
    """A generator block on the ``n`` newest tokens ``x`` ``(N, n, h)``, against cached keys and values.

    Args:
        block: a block of :class:`TrajectoryGenerator` (``generator.blocks[l]``).
        kv: ``(N, 2, S, h)`` keys, values: the first ``S - n`` slots hold the cached tokens'; the
            new tokens' are written into the last ``n`` (in place).
        mask: ``(N, n, S)`` additive (0 / -inf), which slots each new token sees.
        latent_kv: ``(N, 2, n_z, h)``, the plan's cross-attention keys/values (``block.cross.latent_kv``).
        last_only: evaluate only the newest token (the last layer: the others only leave keys).

    Returns:
        ``(N, n, h)``, or ``(N, 1, h)`` with ``last_only``: the block's full-sequence output at those tokens.
    """
    attn, n = block.attn, x.shape[1]
    q, k, v = attn.project(block.ln1(x))  # (N, nh, n, hd)
    keys, values = attn.heads(kv[:, 0]), attn.heads(kv[:, 1])  # (N, nh, S, hd), views of kv
    keys[:, :, -n:], values[:, :, -n:] = k, v
    if last_only:
        x, q, mask = x[:, -1:], q[:, :, -1:], mask[:, -1:]
    x = x + attn.out(F.scaled_dot_product_attention(q, keys, values, attn_mask=mask[:, None]))
    return conditioned(block, x, block.cross.query(block.ln2(x)), latent_kv)
