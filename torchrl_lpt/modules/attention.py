"""Sliding-window causal attention over interleaved ``(s_t, a_t)`` tokens.

Token ``2t`` is the state of step ``t`` and token ``2t + 1`` its action. With a
window of ``w`` *steps*, token ``i`` (step ``t_i = i // 2``) may attend to token
``j`` iff

    j <= i                      (causal: a state never sees its own action)
    t_j > t_i - w               (only the current step and the ``w - 1`` before)

The blocked implementation splits the sequence into blocks of ``w`` steps
(``2w`` tokens). Every query block needs the keys of its own block and of the
block before, so each block does a ``[2w, 4w]`` attention: O(T * w) time and
memory instead of the O(T^2) of a dense ``T x T`` mask; blocks further back are
never touched.

How it avoids copies (:func:`window_attention_padded`, the kernel the generator
uses): the layer input is padded once to ``[B, (nb + 1) * 2w, h]`` -- one block
of padding in front of every sequence, the tail rounded up to whole blocks --
and projected to ``qkv``. Flattened over the batch, that layout is a run of
equal blocks, so the ``(previous, own)`` key pairs of *all* blocks are one
strided view of ``qkv`` (stride one block, length two) and the whole layer is
a handful of batched matmuls on views: no ``cat``, no per-block padding, no
transposes. The first real block of each sequence sees the padding block as
its "previous" one; those scores are set to ``-inf``. Query blocks that are
padding produce finite garbage in padding rows, which the caller drops (and
whose gradient is zero). The mask inside a pair of blocks is the same for
every block, so it is one additive ``[2w, 4w]`` bias, built once.

``state_queries=True`` evaluates only the state tokens' queries (the last
layer of the generator needs nothing else: actions are read at state tokens),
halving that layer's attention, projection, cross-attention and MLP.

On CUDA the generator uses :func:`flex_window_attention` instead: PyTorch's
``flex_attention`` (compiled) with the same rule as a ``BlockMask``, which skips
the blocks of the ``L x L`` score matrix outside the window. On the CPU its
forward runs (eagerly, for the equality test) but torch 2.13 has no CPU backward
for it, so the blocked kernel above stays the CPU path.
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
    "window_attention_padded",
    "pad_to_blocks",
]


def sliding_window_mask(num_tokens: int, window: int, device=None) -> torch.Tensor:
    """Dense ``[L, L]`` boolean mask (True = may attend) of the rule above.

    This is the O(L^2) reference; the blocked kernel never builds it.
    """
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


def pad_to_blocks(x: torch.Tensor, window: int) -> torch.Tensor:
    """``[B, L, h] -> [B, (nb + 1) * 2w, h]``: one zero block in front, the tail zero-padded to whole blocks."""
    blk = 2 * window
    nb = -(-x.shape[1] // blk)
    return F.pad(x, (0, 0, blk, nb * blk - x.shape[1]))


def _views(qkv: torch.Tensor, n_heads: int, head: int, blk: int, query_step: int):
    """Strided ``[nwin, ., hd]`` views of one head: own-block queries, (previous, own) keys and values."""
    B, Lp, h3 = qkv.shape
    h = h3 // 3
    hd = h // n_heads
    nwin = B * Lp // blk - 1
    rows = qkv.view(B * Lp, h3)  # contiguous: every slice below is a view, no copy
    c = head * hd
    q = rows[blk:, c:c + hd].view(nwin, blk, hd)[:, ::query_step]  # own block's queries
    # windows of 2 blocks (previous, own) every block: overlapping views, (nwin, 2 blk, hd);
    # unfold rather than as_strided, which would need the storage offset (a torch.compile graph break)
    k = rows[:, h + c:h + c + hd].unfold(0, 2 * blk, blk).transpose(1, 2)
    v = rows[:, 2 * h + c:2 * h + c + hd].unfold(0, 2 * blk, blk).transpose(1, 2)
    return q, k, v


class _WindowAttention(torch.autograd.Function):
    """Blocked window attention on a padded, fused ``qkv`` (see the module docstring); returns ``[B, Lp / qs, h]``."""

    @staticmethod
    def forward(ctx, qkv, n_heads: int, window: int, query_step: int):
        B, Lp, h3 = qkv.shape
        h, blk = h3 // 3, 2 * window
        hd = h // n_heads
        n_blocks = B * Lp // blk
        bq = blk // query_step
        scale = 1.0 / math.sqrt(hd)
        bias = _pair_bias(window, query_step, qkv.dtype, qkv.device)
        out = qkv.new_empty(n_blocks, bq, h)
        out[0].zero_()  # the first padding block is no query block's output
        probs = []
        for head in range(n_heads):
            q, k, v = _views(qkv, n_heads, head, blk, query_step)
            s = torch.baddbmm(bias, q, k.transpose(1, 2), alpha=scale)  # [nwin, bq, 2blk]
            s[:: Lp // blk, :, :blk] = float("-inf")  # first real block of each sequence: no previous block
            p = torch.softmax(s, dim=-1)
            if n_heads == 1:
                torch.bmm(p, v, out=out[1:])
            else:
                out[1:, :, head * hd:(head + 1) * hd] = torch.bmm(p, v)
            probs.append(p)
        ctx.save_for_backward(qkv, *probs)
        ctx.config = (n_heads, window, query_step, scale)
        return out.view(B, Lp // query_step, h)

    @staticmethod
    def backward(ctx, grad_out):
        qkv, *probs = ctx.saved_tensors
        n_heads, window, query_step, scale = ctx.config
        B, Lp, h3 = qkv.shape
        h, blk = h3 // 3, 2 * window
        hd = h // n_heads
        n_blocks = B * Lp // blk
        bq = blk // query_step
        grad_out = grad_out.contiguous().view(n_blocks, bq, h)[1:]
        # every row is written below except the queries of the first padding block (and the
        # action rows with state queries): only those are zeroed
        grad_qkv = torch.empty_like(qkv, memory_format=torch.contiguous_format)
        rows = grad_qkv.view(n_blocks, blk, h3)
        rows[0, :, :h].zero_()
        if query_step > 1:
            rows[:, 1::query_step, :h].zero_()
        for head, p in enumerate(probs):
            q, k, v = _views(qkv, n_heads, head, blk, query_step)
            dq_view, dk_view, dv_view = _views(grad_qkv, n_heads, head, blk, query_step)
            do = grad_out[..., head * hd:(head + 1) * hd]  # [nwin, bq, hd]
            ds = torch._softmax_backward_data(torch.bmm(do, v.transpose(1, 2)), p, -1, p.dtype)
            ds.mul_(scale)
            dq_view.copy_(torch.bmm(ds, k))
            for view, win in ((dk_view, torch.bmm(ds.transpose(1, 2), q)), (dv_view, torch.bmm(p.transpose(1, 2), do))):
                # a window's halves are the previous block and its own: block i gets the first
                # half of window i and the second half of window i - 1
                prev = view[:, :blk]  # blocks 0 .. nwin - 1
                prev.copy_(win[:, :blk])
                prev[1:].add_(win[:-1, blk:])
                view[-1, blk:].copy_(win[-1, blk:])  # the last block: only an "own" half
        return grad_qkv, None, None, None


def window_attention_padded(qkv: torch.Tensor, n_heads: int, window: int, state_queries: bool = False) -> torch.Tensor:
    """Sliding-window attention on a fused, padded ``qkv``.

    Args:
        qkv: ``[B, Lp, 3h]`` contiguous, the projection of :func:`pad_to_blocks` output
            (``Lp = (nb + 1) * 2w``, first ``2w`` rows of each sequence are padding).
        n_heads: heads ``nh`` (``h = nh * hd``). window: ``w`` in steps.
        state_queries: only evaluate queries at state (even) tokens.

    Returns:
        ``[B, Lp, h]`` (``[B, Lp / 2, h]`` with ``state_queries``) in the same padded
        layout; real token ``i`` is row ``2w + i`` (state ``t``: row ``w + t``).
    """
    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    B, Lp, h3 = qkv.shape
    if Lp % (2 * window) or Lp < 4 * window or h3 % (3 * n_heads):
        raise ValueError(f"qkv must be [B, (nb + 1) * 2w, 3h] with nb >= 1, got {tuple(qkv.shape)} for w={window}")
    return _WindowAttention.apply(qkv.contiguous(), n_heads, window, 2 if state_queries else 1)


def sliding_window_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, window: int
) -> torch.Tensor:
    """Causal attention restricted to the last ``window`` steps, in O(L * window).

    Args:
        q, k, v: ``[B, nh, L, hd]`` over interleaved state/action tokens (L may be odd).
        window: window ``w`` in steps (>= 1).

    Returns:
        ``[B, nh, L, hd]``, equal to dense attention with :func:`sliding_window_mask`.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    B, nh, L, hd = q.shape
    if L <= 2 * window:  # a single block: plain masked attention is already O(L * w)
        mask = sliding_window_mask(L, window, q.device)
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    qkv = torch.cat([t.transpose(1, 2).reshape(B, L, nh * hd) for t in (q, k, v)], dim=-1)  # (B, L, 3h)
    out = window_attention_padded(pad_to_blocks(qkv, window), nh, window)  # (B, Lp, h)
    out = out[:, 2 * window: 2 * window + L]
    return out.reshape(B, L, nh, hd).transpose(1, 2)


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
