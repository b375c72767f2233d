"""Trajectory generator ``p_beta(a_t | s_{t-K+1:t}, a_{t-K+1:t-1}, z)``.

A causal Transformer over interleaved tokens ``(s_1, a_1, ..., s_T, a_T)``; every
block is (sliding-window self-attention, cross-attention to the latent tokens of
``z``, MLP). The action ``a_t`` is predicted from the output at the *state* token
``s_t``, which by the causal rule cannot see ``a_t``.

Context length ``K`` (in steps) is the paper's finite context: the prediction of
``a_t`` depends on steps ``t-K+1 .. t`` only. Stacked windowed layers widen the
receptive field (layers of windows ``w_1..w_L`` see ``1 + sum_l (w_l - 1)``
steps), so the ``K - 1`` past steps are split over the layers: ``w_l = (K-1)//L + 1``,
plus one for the first ``(K-1) % L`` layers, and the receptive field is exactly
``K``. An explicit ``attention_window`` gives every layer that window instead
(then the receptive field is ``L(w-1)+1`` steps, as in the
official code whose 3 layers each see 64 tokens = 32 steps).

Position information: a learned embedding of the absolute timestep (the step
index within the episode, clamped to ``max_timestep - 1``) is added to both the
state and the action token of a step, as in Decision Transformer. The official
LPT code used none (all position ids were zero).

This file is the model. Its fast paths compute the same numbers elsewhere, each behind an equality test:
the KV-cache acting step in :mod:`.cache`, the likelihood's z-independent prefix and the dropout in
:mod:`.fastpaths`, the window-attention kernels in :mod:`.attention`.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn
from torch.utils.checkpoint import checkpoint

from .attention import flex_attention_available, flex_window_attention, sliding_window_attention
from .fastpaths import MaskDropout, prefix_log_prob_fn

__all__ = ["TrajectoryGenerator", "make_trajectory_generator"]

ATTENTION_BACKENDS = ("auto", "blocked", "flex")


class _SelfAttention(nn.Module):
    """Causal self-attention over the last ``window`` steps (the rule of :mod:`.attention`)."""

    def __init__(self, hidden: int, n_heads: int, window: int, dropout: float, backend: str = "auto"):
        super().__init__()
        self.n_heads, self.window, self.backend = n_heads, window, backend
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.proj = nn.Linear(hidden, hidden)
        self.drop = MaskDropout(dropout)

    def heads(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, L, h) -> (B, nh, L, hd)``, a view."""
        B, L, h = x.shape
        return x.view(B, L, self.n_heads, h // self.n_heads).transpose(1, 2)

    def project(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Queries, keys and values of the (normalised) tokens ``x`` ``(B, L, h)``: each ``(B, nh, L, hd)``."""
        return tuple(map(self.heads, self.qkv(x).chunk(3, dim=-1)))

    def out(self, y: torch.Tensor) -> torch.Tensor:
        """``(B, nh, L, hd) -> (B, L, h)``: heads merged, output projection, dropout."""
        B, nh, L, hd = y.shape
        return self.drop(self.proj(y.transpose(1, 2).reshape(B, L, nh * hd)))

    def forward(self, x: torch.Tensor, state_only: bool = False) -> torch.Tensor:
        """``(B, L, h) -> (B, L, h)``; ``state_only``: the state (even) tokens' outputs only, ``(B, ceil(L / 2), h)``."""
        q, k, v = self.project(x)  # (B, nh, L, hd)
        attend = flex_window_attention if self._flex(x) else sliding_window_attention
        return self.out(attend(q, k, v, self.window, state_queries=state_only))

    def _flex(self, x: torch.Tensor) -> bool:
        """flex_attention for this input: ``"flex"`` always, ``"auto"`` on CUDA, ``"blocked"`` never."""
        return self.backend == "flex" or (self.backend == "auto" and x.is_cuda and flex_attention_available())


class _CrossAttention(nn.Module):
    """Tokens attend to the latent tokens of ``z`` (no mask: every token sees the whole plan)."""

    def __init__(self, hidden: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(hidden, hidden)
        self.kv = nn.Linear(hidden, 2 * hidden)
        self.proj = nn.Linear(hidden, hidden)
        self.drop = MaskDropout(dropout)

    def query(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, L, h) -> (B, nh, L, hd)``: the queries of the (normalised) tokens ``x``."""
        B, L, h = x.shape
        return self.q(x).view(B, L, self.n_heads, h // self.n_heads).transpose(1, 2)

    def latent_kv(self, zt: torch.Tensor) -> torch.Tensor:
        """``(B, n_z, h) -> (B, 2, n_z, h)``: keys and values of the latent tokens."""
        B, n_z, h = zt.shape
        return self.kv(zt).view(B, n_z, 2, h).transpose(1, 2)

    def attend(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        """Queries ``(B, nh, L, hd)`` against the latent keys/values ``(B, 2, n_z, h)``: ``(B, L, h)``."""
        B, nh, L, hd = q.shape
        k, v = (t.view(B, -1, nh, hd).transpose(1, 2) for t in kv.unbind(1))  # (B, nh, n_z, hd)
        y = F.scaled_dot_product_attention(q, k, v)  # (B, nh, L, hd)
        return self.drop(self.proj(y.transpose(1, 2).reshape(B, L, nh * hd)))

    def forward(self, x: torch.Tensor, zt: torch.Tensor) -> torch.Tensor:
        """``x`` ``(B, L, h)`` attends to the latent tokens ``zt`` ``(B, n_z, h)``: ``(B, L, h)``."""
        return self.attend(self.query(x), self.latent_kv(zt))


class _Block(nn.Module):
    """``x + SelfAttn(ln1(x))``, then ``+ CrossAttn(ln2(x), z)``, then ``+ MLP(ln3(x))``."""

    def __init__(self, hidden: int, n_heads: int, window: int, dropout: float, backend: str = "auto"):
        super().__init__()
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(hidden), nn.LayerNorm(hidden), nn.LayerNorm(hidden)
        self.attn = _SelfAttention(hidden, n_heads, window, dropout, backend)
        self.cross = _CrossAttention(hidden, n_heads, dropout)
        self.mlp = nn.Sequential(
            nn.Linear(hidden, 4 * hidden), nn.ReLU(), nn.Linear(4 * hidden, hidden), MaskDropout(dropout)
        )

    def forward(self, x: torch.Tensor, zt: torch.Tensor, state_only: bool = False) -> torch.Tensor:
        """``x`` ``(B, L, h)``, latent tokens ``zt`` ``(B, n_z, h)``; ``state_only``: the state tokens' outputs only
        (the last block: actions are read there, its action tokens only serve as keys), ``(B, ceil(L / 2), h)``."""
        x = (x[:, 0::2] if state_only else x) + self.attn(self.ln1(x), state_only)
        x = x + self.cross(self.ln2(x), zt)
        return x + self.mlp(self.ln3(x))


class TrajectoryGenerator(nn.Module):
    """``p_beta(tau | z)``: predicts each action from the last ``K`` steps and ``z``.

    Args:
        obs_dim: size of the (flat) observation.
        action_dim: size of the continuous action, or number of discrete actions.

    Keyword Args:
        latent_shape: shape of ``z`` ``(n_latent_tokens, latent_dim)``; default ``(4, 128)``, as
            :class:`~torchrl_lpt.config.LPTConfig` (4 tokens of the embedding size, the official code's).
        context_length: ``K``, the finite context in steps (>= 1).
        hidden: embedding size. n_layers, n_heads: Transformer size.
        discrete: categorical action head over one-hot actions instead of a Gaussian.
        action_low, action_high: bounds; when given (continuous only) the mean is tanh-squashed into them.
        attention_window: one window (steps) for every layer; default: split ``K`` as above.
        max_timestep: size of the timestep embedding table.
        obs_loc, obs_scale: observation normalisation ``[obs_dim]`` (buffers: checkpoints carry them).
        dropout: dropout probability.
        action_std: ``sigma_a`` of the Gaussian action likelihood ``N(mu, sigma_a^2 I)`` (continuous only):
            0.5 (default, as :class:`~torchrl_lpt.config.LPTConfig`); the paper writes 1.0, the official
            code's energy ``sum (a - mu)^2`` is 1/2 (docs/model.md).
        latent_init: init of the ``z`` pathway (``embed_latent``, every cross-attention's ``kv``, ``proj``):
            ``"default"`` (default, as the config): ``nn.Linear``'s, so ``z`` moves the actions from the
            first step; ``"gpt"``: ``N(0, 0.02)`` like every other layer (the paper's code).
        action_token_dropout: in training, the probability of hiding an input action token (its timestep
            embedding stays), per step, so that ``z`` has to carry more. 0 (default): the paper's model.
            *Experimental*: kept for study, not an :class:`~torchrl_lpt.config.LPTConfig` field (on
            maze2d-umaze 0.5 made the plan carry more and the policy act worse).
        activation_checkpoint: in training, keep only each block's input for the backward and recompute the
            block there (``torch.utils.checkpoint``, dropout replayed: the same gradients): the MLE pass's
            memory falls to about one block's activations, at one more forward of the blocks. Default False.
        attention: the windowed self-attention's kernel. ``"auto"`` (default): ``flex_attention`` on CUDA,
            the blocked kernel of :mod:`.attention` on the CPU; ``"blocked"`` / ``"flex"``: that one
            everywhere (flex has no CPU backward in torch 2.13). The KV-cache step is dense either way.
    """

    def __init__(self, obs_dim: int, action_dim: int, *, latent_shape: Sequence[int] = (4, 128),
                 context_length: int = 32, hidden: int = 128, n_layers: int = 3, n_heads: int = 1,
                 discrete: bool = False, action_low: torch.Tensor | float | None = None,
                 action_high: torch.Tensor | float | None = None, attention_window: int | None = None,
                 max_timestep: int = 1000, obs_loc: torch.Tensor | None = None,
                 obs_scale: torch.Tensor | None = None, dropout: float = 0.1, action_std: float = 0.5,
                 latent_init: str = "default", action_token_dropout: float = 0.0, attention: str = "auto",
                 activation_checkpoint: bool = False):
        super().__init__()
        for ok, problem in [
            (attention in ATTENTION_BACKENDS, f"attention must be one of {ATTENTION_BACKENDS}, got {attention!r}"),
            (attention != "flex" or flex_attention_available(),
             "attention='flex' needs torch.nn.attention.flex_attention (torch >= 2.5)"),
            (action_std > 0, f"action_std must be > 0, got {action_std}"),
            (latent_init in ("gpt", "default"), f"latent_init must be 'gpt' or 'default', got {latent_init!r}"),
            (0 <= action_token_dropout < 1, f"action_token_dropout must be in [0, 1), got {action_token_dropout}"),
            (context_length >= 1, f"context_length K must be >= 1 step, got {context_length}"),
            (n_layers >= 1 and hidden % n_heads == 0,
             f"hidden={hidden} must be divisible by n_heads={n_heads}; n_layers={n_layers} >= 1"),
            (len(latent_shape) == 2, f"latent_shape must be (n_latent_tokens, latent_dim), got {tuple(latent_shape)}"),
            (obs_dim >= 1 and action_dim >= 1, f"obs_dim and action_dim must be >= 1, got {obs_dim}, {action_dim}"),
        ]:
            if not ok:
                raise ValueError(problem)
        self.action_std, self.action_token_dropout = float(action_std), float(action_token_dropout)
        self.activation_checkpoint = bool(activation_checkpoint)
        self.obs_dim, self.action_dim, self.discrete = obs_dim, action_dim, discrete
        self.latent_shape, self.context_length, self.max_timestep = tuple(latent_shape), context_length, max_timestep
        if attention_window is not None:
            windows = [attention_window] * n_layers
        else:
            q, r = divmod(context_length - 1, n_layers)
            windows = [q + 1 + (layer < r) for layer in range(n_layers)]
        self.attention_windows = windows
        self.receptive_field = 1 + sum(w - 1 for w in windows)
        self.register_buffer("obs_loc", _as_vector(obs_loc, obs_dim, 0.0, "obs_loc"))
        self.register_buffer("obs_scale", _as_vector(obs_scale, obs_dim, 1.0, "obs_scale"))
        self.squash = action_low is not None and action_high is not None and not discrete
        self.register_buffer("action_low", _as_vector(action_low, action_dim, -1.0, "action_low"))
        self.register_buffer("action_high", _as_vector(action_high, action_dim, 1.0, "action_high"))

        self.embed_state = nn.Linear(obs_dim, hidden)
        self.embed_action = nn.Linear(action_dim, hidden)
        self.embed_timestep = nn.Embedding(max_timestep, hidden)
        self.embed_latent = nn.Linear(latent_shape[1], hidden)
        self.latent_pos = nn.Parameter(torch.zeros(latent_shape[0], hidden))
        self.ln_in = nn.LayerNorm(hidden)
        self.drop = MaskDropout(dropout)
        self.blocks = nn.ModuleList(_Block(hidden, n_heads, w, dropout, attention) for w in windows)
        self.ln_out = nn.LayerNorm(hidden)
        self.head = nn.Linear(hidden, action_dim)
        self.apply(_init_weights)
        if latent_init == "default":
            for m in [self.embed_latent, *(m for b in self.blocks for m in (b.cross.kv, b.cross.proj))]:
                m.reset_parameters()

    def embed_tokens(self, observation, action, timestep=None) -> torch.Tensor:
        """Interleaved token embeddings ``(B, 2T, h)``: ``s_1, a_1, s_2, ...`` (timestep ``[B, T]`` or ``[T]`` >= 0,
        default ``0..T-1``)."""
        B, T, _ = observation.shape
        if timestep is None:
            timestep = torch.arange(T, device=observation.device)
        t_emb = self.embed_timestep(timestep.clamp(max=self.max_timestep - 1))  # (B or 1, T, h)
        s = self.embed_state(self.normalize_observation(observation)) + t_emb
        a = self.embed_action(action)
        if self.training and self.action_token_dropout > 0:  # hide some actions: z has to carry more
            a = a * (torch.rand(B, T, 1, device=a.device) >= self.action_token_dropout)
        a = a + t_emb
        x = torch.stack([s, a], dim=2).reshape(B, 2 * T, -1)  # (B, 2T, h)
        return self.drop(self.ln_in(x))

    def embed_z(self, z: torch.Tensor) -> torch.Tensor:
        """``[B, n_z, d_z] -> [B, n_z, hidden]`` latent tokens for cross-attention."""
        if z.shape[-2:] != self.latent_shape:
            raise ValueError(f"z must end in latent_shape {self.latent_shape}, got {tuple(z.shape)}")
        return self.embed_latent(z) + self.latent_pos

    def action_output(self, h: torch.Tensor) -> torch.Tensor:
        """The action head: hidden states ``[..., hidden]`` of state tokens -> predictions ``[..., action_dim]``
        (squashed into the action bounds when the generator has them)."""
        out = self.head(self.ln_out(h))
        if self.squash:
            out = self.action_low + (self.action_high - self.action_low) * (torch.tanh(out) + 1) / 2
        return out

    def normalize_observation(self, observation: torch.Tensor) -> torch.Tensor:
        """``(observation - obs_loc) / obs_scale`` ``[..., obs_dim]``: the units the generator reads observations in
        (also where :class:`~torchrl_lpt.LPTActor`'s ``plan_bank_start_k`` measures how near two starts are)."""
        return (observation - self.obs_loc) / self.obs_scale

    def forward(self, observation: torch.Tensor, action: torch.Tensor, z: torch.Tensor,
                timestep: torch.Tensor | None = None) -> torch.Tensor:
        """Predict every action of a trajectory in one pass.

        Args:
            observation: ``[B, T, obs_dim]`` raw observations.
            action: ``[B, T, action_dim]`` (one-hot if discrete); ``a_t`` is only
                used to predict ``a_{t+1..}``. Padding goes on the right (causality hides it).
            z: ``[B, n_z, d_z]`` latent plan ``U_alpha(z0)``.
            timestep: ``[B, T]`` or ``[T]`` step indices, default ``0..T-1``.

        Returns:
            ``[B, T, action_dim]``: the Gaussian mean (continuous) or logits (discrete).
        """
        self.validate_inputs(observation, action)
        x = self.embed_tokens(observation, action, timestep)  # (B, 2T, h)
        zt = self.embed_z(z)  # (B, n_z, h)
        last = len(self.blocks) - 1
        recompute = self.activation_checkpoint and self.training and torch.is_grad_enabled()
        for i, block in enumerate(self.blocks):
            if recompute:
                x = checkpoint(block, x, zt, i == last, use_reentrant=False)
            else:
                x = block(x, zt, state_only=i == last)  # (B, 2T, h); after the last block (B, T, h)
        return self.action_output(x)

    def log_prob(self, observation: torch.Tensor, action: torch.Tensor, z: torch.Tensor,
                 mask: torch.Tensor | None = None, action_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``sum_t log p_beta(a_t | s_{t-K+1:t}, a_{t-K+1:t-1}, z)`` over valid steps: ``[B]``.

        Continuous: Gaussian with std ``action_std`` (constants dropped, i.e. ``-||a - mu||^2 / (2 sigma_a^2)``).
        Discrete: categorical over the logits, restricted to ``action_mask`` when given.
        """
        return self.step_log_prob(self(observation, action, z), action, mask, action_mask).sum(-1)

    def log_prob_fn(self, observation, action, mask=None, action_mask=None):
        """``z -> log_prob(observation, action, z, mask, action_mask)`` ``[B]`` for a fixed trajectory (the
        Langevin posterior evaluates it at several ``z``). What does not depend on ``z`` is computed once
        (:func:`~torchrl_lpt.modules.fastpaths.prefix_log_prob_fn`) where that is exact: the module is not
        training (no dropout to redraw) and no parameter would need a gradient through it."""
        self.validate_inputs(observation, action)
        if not self.training and not (torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())):
            return prefix_log_prob_fn(self, observation, action, mask, action_mask)
        return lambda z: self.log_prob(observation, action, z, mask, action_mask)

    def step_log_prob(self, pred, action, mask=None, action_mask=None) -> torch.Tensor:
        """Per-step log-likelihood ``[B, T]`` of ``action`` under predictions ``pred``; padding is 0."""
        if self.discrete:
            if action_mask is not None:
                pred = pred.masked_fill(~action_mask, float("-inf"))
            lp = (action * torch.log_softmax(pred, -1).clamp_min(-1e4)).sum(-1)
        else:
            lp = (action - pred).pow(2).sum(-1) * (-0.5 / self.action_std**2)
        if mask is not None:
            lp = torch.where(mask, lp, torch.zeros((), dtype=lp.dtype, device=lp.device))
        return lp

    def validate_inputs(self, observation, action):
        """Raise ``ValueError`` naming the problem if ``observation`` / ``action`` do not fit this generator
        (``[B, T, obs_dim]``, and ``[B, T, action_dim]`` or ``[B, T]`` indices when discrete)."""
        if observation.ndim != 3 or observation.shape[-1] != self.obs_dim:
            raise ValueError(f"observation must be [B, T, obs_dim={self.obs_dim}], got {tuple(observation.shape)}")
        if action.shape[:-1] != observation.shape[:-1] or action.shape[-1] != self.action_dim:
            kind = "one-hot n_actions" if self.discrete else "action_dim"
            raise ValueError(f"action must be [B, T, {kind}={self.action_dim}] matching observation "
                             f"{tuple(observation.shape)}, got {tuple(action.shape)}")


def _as_vector(value, dim: int, default: float, name: str) -> torch.Tensor:
    value = torch.full((dim,), default) if value is None else torch.as_tensor(value, dtype=torch.float32).flatten()
    if value.numel() not in (1, dim):
        raise ValueError(f"{name} must have {dim} entries, got {value.numel()}")
    return value.expand(dim).clone()


def _init_weights(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, std=0.02)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.normal_(m.weight, std=0.02)


def make_trajectory_generator(obs_dim: int, action_dim: int, *, in_keys: Sequence[str] = ("observation", "action", "z"),
                              out_key: str = "action_pred", **kwargs) -> TensorDictModule:
    """:class:`TrajectoryGenerator` as a ``TensorDictModule``: ``(observation, action, z) -> action_pred``."""
    return TensorDictModule(TrajectoryGenerator(obs_dim, action_dim, **kwargs), in_keys=list(in_keys),
                            out_keys=[out_key])
