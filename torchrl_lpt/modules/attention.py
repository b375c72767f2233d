"""Sliding-window causal attention over interleaved ``(s_t, a_t)`` tokens.

Token ``2t`` is the state of step ``t`` and token ``2t + 1`` its action. With a
window of ``w`` *steps*, token ``i`` (step ``t_i = i // 2``) may attend to token
``j`` iff

    j <= i                      (causal: a state never sees its own action)
    t_j > t_i - w               (only the current step and the ``w - 1`` before)

Every kernel here takes ``q, k, v`` ``[B, nh, L, hd]``, like
``F.scaled_dot_product_attention``, and returns ``[B, nh, Lq, hd]``;
``state_queries=True`` evaluates only the state tokens' queries (``Lq = ceil(L / 2)``:
the last layer of the generator needs nothing else, actions are read at state
tokens), halving that layer's attention, projection, cross-attention and MLP.

:func:`sliding_window_attention` (the CPU path) splits the sequence into blocks
of ``w`` steps (``2w`` tokens). Every query block needs the keys of its own
block and of the block before, so each block does a ``[2w, 4w]`` attention:
O(L * w) time and memory instead of the O(L^2) of a dense ``L x L`` mask. Each
of ``q, k, v`` is padded once, one block of zeros in front of every sequence and
the tail rounded up to whole blocks; per head, flattened over the batch, that
layout is a run of equal blocks, so the ``(previous, own)`` key pairs of *all*
blocks are one strided view (stride one block, length two) and a head is a
handful of batched matmuls on views. The first real block of each sequence
sees the padding block as its "previous" one; those scores are set to
``-inf``. Query blocks that are padding produce finite garbage in padding rows,
which are dropped (and whose gradient is zero). The mask inside a pair of
blocks is the same for every block: one additive ``[2w, 4w]`` bias, built once.

Its backward is written by hand (:class:`_WindowAttention`, public ops only), one
head at a time. A training step of the hopper small profile (batch 16, 4 heads)
takes 1.17-1.19x the CPU time at K = 20, T = 1000 with autograd differentiating the
same forward (1.05-1.10x at K = 64, T = 430) and 1.24-1.25x with
``F.scaled_dot_product_attention`` on the blocks (1.09-1.15x), two runs of
``python -m benchmarks.bench_kernels``; peak memory differs by less than those runs'
noise (+-7%). Its equality tests are in ``tests/core/test_core_attention.py``.

On CUDA the generator uses :func:`flex_window_attention` instead: PyTorch's
``flex_attention`` (compiled) with the same rule as a ``BlockMask``, which skips
the blocks of the ``L x L`` score matrix outside the window. On the CPU its
forward runs (eagerly, for the equality test) but torch 2.13 has no CPU backward
for it, so the blocked kernel stays the CPU path.
"""
from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F

__all__ = [
    "flex_attention_available",
    "flex_window_attention",
    "sliding_window_attention",
    "sliding_window_mask",
]


def sliding_window_mask(num_tokens: int, window: int, device=None) -> torch.Tensor:
    """Dense ``[L, L]`` boolean mask (True = may attend) of the rule above: the O(L^2) reference, which the
    blocked kernel never builds."""
    idx = torch.arange(num_tokens, device=device)
    steps = idx // 2
    causal = idx[None, :] <= idx[:, None]
    in_window = steps[None, :] > steps[:, None] - window
    return causal & in_window


@functools.lru_cache(maxsize=64)
def _pair_bias(window: int, query_step: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Additive ``[2w / query_step, 4w]`` mask (0 or -inf) of a query block against its (previous, own) keys."""
    blk = 2 * window
    q = torch.arange(0, blk, query_step, device=device)[:, None]  # local query token
    k = torch.arange(2 * blk, device=device)[None, :] - blk  # local key token, own block at 0
    allowed = (k <= q) & (torch.div(k, 2, rounding_mode="floor") > q // 2 - window)
    bias = torch.zeros(allowed.shape, dtype=dtype, device=device)
    return bias.masked_fill_(~allowed, float("-inf"))


def _block_views(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, blk: int, query_step: int):
    """Padded rows ``[R, hd]`` of one head (``R`` a multiple of the block ``blk``) -> ``[nwin, ., hd]``
    views: every block's queries (but the first's) and its (previous, own) keys and values."""
    nwin = q.shape[0] // blk - 1
    qb = q[blk:].view(nwin, blk, -1)[:, ::query_step]
    # windows of 2 blocks (previous, own) every block: overlapping views, (nwin, 2 blk, hd);
    # unfold rather than as_strided, which would need the storage offset (a torch.compile graph break)
    kb, vb = (t.unfold(0, 2 * blk, blk).transpose(1, 2) for t in (k, v))
    return qb, kb, vb


class _WindowAttention(torch.autograd.Function):
    """Blocked window attention on padded rows ``q, k, v`` ``[nh, R, hd]`` (see the module docstring).

    Returns ``[nh, R / 2w, 2w / query_step, hd]``: every block's outputs (the first block's are zero).
    ``seq_blocks``: blocks per sequence, its padding block included. One head at a time, so that the
    scores held at once are one head's.
    """

    @staticmethod
    def forward(ctx, q, k, v, window: int, query_step: int, seq_blocks: int):
        blk = 2 * window
        scale = 1.0 / math.sqrt(q.shape[-1])
        bias = _pair_bias(window, query_step, q.dtype, q.device)
        out = q.new_empty(q.shape[0], q.shape[1] // blk, blk // query_step, q.shape[-1])
        out[:, 0].zero_()  # the first padding block is no window's query block
        probs = []
        for head in range(q.shape[0]):
            qb, kb, vb = _block_views(q[head], k[head], v[head], blk, query_step)
            s = torch.baddbmm(bias, qb, kb.transpose(1, 2), alpha=scale)  # (nwin, bq, 2 blk)
            s[::seq_blocks, :, :blk] = float("-inf")  # first real block of each sequence: no previous block
            p = torch.softmax(s, dim=-1)
            torch.bmm(p, vb, out=out[head, 1:])
            probs.append(p)
        ctx.save_for_backward(q, k, v, *probs)
        ctx.config = (window, query_step, scale)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        q, k, v, *probs = ctx.saved_tensors
        window, query_step, scale = ctx.config
        blk = 2 * window
        dq, dk, dv = torch.zeros_like(q), torch.empty_like(k), torch.empty_like(v)
        for head, p in enumerate(probs):
            qb, kb, vb = _block_views(q[head], k[head], v[head], blk, query_step)
            do = grad_out[head, 1:]  # (nwin, bq, hd)
            dp = torch.bmm(do, vb.transpose(1, 2))
            ds = dp.sub_((dp * p).sum(-1, keepdim=True)).mul_(p).mul_(scale)  # the softmax's backward, scaled
            dq[head, blk:].view(qb.shape[0], blk, -1)[:, ::query_step] = torch.bmm(ds, kb)
            for grad, win in ((dk, torch.bmm(ds.transpose(1, 2), qb)), (dv, torch.bmm(p.transpose(1, 2), do))):
                # window i holds blocks (i, i + 1): block j gets the first half of window j, the second of j - 1
                blocks = grad[head].view(-1, blk, grad.shape[-1])
                blocks[:-1] = win[:, :blk]
                blocks[1:-1] += win[:-1, blk:]
                blocks[-1] = win[-1, blk:]
        return dq, dk, dv, None, None, None


def sliding_window_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, window: int,
                             state_queries: bool = False) -> torch.Tensor:
    """Causal attention restricted to the last ``window`` steps, in O(L * window).

    Args:
        q, k, v: ``[B, nh, L, hd]`` over interleaved state/action tokens (L may be odd).
        window: window ``w`` in steps (>= 1).
        state_queries: only evaluate the queries at state (even) tokens.

    Returns:
        ``[B, nh, L, hd]`` (``[B, nh, ceil(L / 2), hd]`` with ``state_queries``), equal to dense
        attention with :func:`sliding_window_mask` (its rows ``0::2`` with ``state_queries``).
    """
    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    B, nh, L, hd = q.shape
    if L <= 2 * window:  # a single block: plain masked attention is already O(L * w)
        mask = sliding_window_mask(L, window, q.device)
        if state_queries:
            q, mask = q[:, :, 0::2], mask[0::2]
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    blk, step = 2 * window, 2 if state_queries else 1
    nb = -(-L // blk)
    # (nh, B, (nb + 1) 2w, hd): per head, the sequences one after another, each behind a zero block
    rows = (F.pad(t.transpose(0, 1), (0, 0, blk, nb * blk - L)).view(nh, -1, hd) for t in (q, k, v))
    out = _WindowAttention.apply(*rows, window, step, nb + 1).view(nh, B, -1, hd)
    return out[:, :, blk // step: blk // step + -(-L // step)].transpose(0, 1)


# ---------------------------------------------------------------------------- flex_attention (CUDA)
_FLEX_BUCKET = 128  # compiled kernels are specialised on the length: pad it to a multiple (fewer recompiles)


def flex_attention_available() -> bool:
    """``torch.nn.attention.flex_attention`` can be imported (torch >= 2.5)."""
    try:
        from torch.nn.attention import flex_attention  # noqa: F401
    except ImportError:
        return False
    return True


@functools.lru_cache(maxsize=128)
def _window_block_mask(q_len: int, kv_len: int, window: int, query_step: int, device: str):
    """The sliding-window causal rule as a ``BlockMask``; query ``i`` is token ``query_step * i``."""
    from torch.nn.attention.flex_attention import create_block_mask

    def allowed(b, h, q_idx, kv_idx):
        token = q_idx * query_step
        return (kv_idx <= token) & (kv_idx // 2 > token // 2 - window)

    return create_block_mask(allowed, None, None, q_len, kv_len, device=device)


@functools.lru_cache(maxsize=1)
def _compiled_flex():
    from torch.nn.attention.flex_attention import flex_attention

    return torch.compile(flex_attention)


def flex_window_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, window: int,
                          state_queries: bool = False, compiled: bool | None = None) -> torch.Tensor:
    """Sliding-window causal attention through ``flex_attention`` and a block mask.

    Args:
        q, k, v: ``[B, nh, L, hd]`` over interleaved state/action tokens.
        window: ``w`` in steps (>= 1).
        state_queries: evaluate only the queries at state (even) tokens.
        compiled: run the ``torch.compile``-d kernel (default: on CUDA; the eager one elsewhere,
            which is a reference, not a fast path, and has no CPU backward in torch 2.13).

    Returns:
        ``[B, nh, L, hd]`` (``[B, nh, ceil(L / 2), hd]`` with ``state_queries``), equal to
        :func:`sliding_window_attention` (rows ``0::2`` of it with ``state_queries``).
    """
    from torch.nn.attention.flex_attention import flex_attention

    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    compiled = q.is_cuda if compiled is None else compiled
    L = q.shape[2]
    if state_queries:
        q = q[:, :, 0::2]
    n_q = q.shape[2]
    if compiled:  # padding at the end is never attended by a real query (causal), and its rows are dropped
        Lp = -(-L // _FLEX_BUCKET) * _FLEX_BUCKET
        k, v = (F.pad(t, (0, 0, 0, Lp - L)) for t in (k, v))
        q = F.pad(q, (0, 0, 0, (Lp // 2 if state_queries else Lp) - n_q))
    mask = _window_block_mask(q.shape[2], k.shape[2], window, 2 if state_queries else 1, str(q.device))
    out = (_compiled_flex() if compiled else flex_attention)(q, k, v, block_mask=mask)
    return out[:, :, :n_q]
