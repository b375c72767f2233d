"""Where the remaining time goes: ``torch.profiler`` over one training step and over acting steps.

Operators are grouped by what they serve (by name, and by shape for the MLP's GEMMs); what
the profiled wall time does not spend inside operators is Python and dispatch overhead
(profiler overhead included, so it is an upper bound).
"""
from __future__ import annotations

import dataclasses
import time

from .common import HOPPER, ModelConfig, Table, cli, make_actor, runner, train_step

CATEGORIES = [
    "MLP GEMMs", "MLP ReLU", "other GEMMs (qkv, proj, cross-attn q/kv/proj, embeddings)",
    "self-attention kernel (blocked)", "cross-attention (SDPA)", "LayerNorm", "UNet prior (conv, GroupNorm, Mish)",
    "dropout", "optimizer", "copies, padding, stacking", "other elementwise / reductions",
]


def _category(name: str, shapes, hidden: int) -> str | None:
    n = name.lower()
    if n in ("aten::mm", "aten::addmm"):
        big = [s for s in shapes if s]
        if any(4 * hidden in s for s in big) and any(s[0] >= 64 for s in big if len(s) == 2):
            return CATEGORIES[0]
        return CATEGORIES[2]
    if n in ("aten::clamp_min", "aten::relu", "aten::relu_", "aten::threshold_backward", "aten::clamp_min_"):
        return CATEGORIES[1]
    if n in ("aten::baddbmm", "aten::bmm", "aten::_softmax", "aten::_softmax_backward_data") or "windowattention" in n:
        return CATEGORIES[3]
    if "scaled_dot_product" in n:
        return CATEGORIES[4]
    if "layer_norm" in n:
        return CATEGORIES[5]
    if any(k in n for k in ("conv", "group_norm", "mish", "sigmoid")):
        return CATEGORIES[6]
    if any(k in n for k in ("bernoulli", "dropout")):
        return CATEGORIES[7]
    if any(k in n for k in ("_foreach", "optimizer", "adam", "lerp", "addcdiv", "addcmul")):
        return CATEGORIES[8]
    if n in ("aten::copy_", "aten::cat", "aten::stack", "aten::constant_pad_nd", "aten::fill_", "aten::zero_",
             "aten::clone", "aten::contiguous", "aten::index", "aten::index_put_", "aten::unfold_backward",
             "aten::embedding", "aten::embedding_dense_backward", "aten::zeros_like", "aten::masked_fill_"):
        return CATEGORIES[9]
    if n.startswith("aten::") and n[6:] not in _COMPOSITE_OR_VIEW:
        return CATEGORIES[10]
    return None  # composites / views: their time is in their children or is overhead


_COMPOSITE_OR_VIEW = {
    "linear", "matmul", "view", "reshape", "_reshape_alias", "empty", "empty_like", "empty_strided",
    "as_strided", "transpose", "permute", "expand", "slice", "select", "t", "unsqueeze", "squeeze", "detach",
    "alias", "split", "split_with_sizes", "chunk", "narrow", "to", "_to_copy", "lift_fresh", "unbind",
    "result_type", "resolve_conj", "resolve_neg", "scaled_dot_product_attention", "dropout", "layer_norm",
    "group_norm", "conv1d", "conv_transpose1d", "convolution", "_convolution", "contiguous", "unflatten",
    "flatten", "expand_as", "view_as", "squeeze_", "unsqueeze_", "new_empty", "new_zeros", "ones_like",
    "zeros", "ones", "full", "arange", "scalar_tensor", "item", "_local_scalar_dense", "is_nonzero", "numpy_t",
}


def breakdown(fn, hidden: int, repeats: int = 1) -> dict:
    """Profile ``repeats`` calls of ``fn``; ms per call per category, plus overhead."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        w0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        wall = (time.perf_counter() - w0) / repeats
    out = dict.fromkeys(CATEGORIES, 0.0)
    for ev in prof.key_averages(group_by_input_shape=True):
        shapes = [tuple(s) for s in (ev.input_shapes or []) if isinstance(s, (list, tuple))]
        cat = _category(ev.key, shapes, hidden)
        if cat is not None:
            out[cat] += ev.self_cpu_time_total / 1e6 / repeats
    ops = sum(out.values())
    out["Python + dispatch overhead (incl. profiler)"] = max(wall - ops, 0.0)
    return {"profiled_wall_s": wall, "categories_s": out}


def measure_profile(spec: dict) -> dict:
    """Worker task: breakdown of one training step and of ``act_steps`` cached acting steps."""
    import torch
    from tensordict import TensorDict

    from .common import config_from_dict

    cfg = config_from_dict(spec["cfg"])
    train = breakdown(train_step(cfg, "ours", spec["batch"], spec["T"]), cfg.hidden)
    actor = make_actor(cfg, plan_steps=1)
    N = spec["n_envs"]
    with torch.no_grad():
        out = actor(TensorDict({"observation": torch.randn(N, cfg.obs_dim),
                                "is_init": torch.ones(N, 1, dtype=torch.bool)}, [N]))
        state = TensorDict({k: out["next", k] for k in actor.state_keys}, [N])
        state["is_init"] = torch.zeros(N, 1, dtype=torch.bool)
        state["observation"] = torch.randn(N, cfg.obs_dim)

        def act():
            actor(state.clone(recurse=False))

        acting = breakdown(act, cfg.hidden, repeats=spec["act_steps"])
    plan = breakdown(lambda: actor.plan(N), cfg.hidden)
    return {"train": train, "act": acting, "plan": plan}


def tables(*, threads: int = 1, quick: bool = False, tune_malloc: bool = True, isolated: bool = True,
           cfg: ModelConfig = HOPPER, batch: int = 4, T: int = 1000, n_envs: int = 16):
    run = runner(isolated)
    r = run("profile", dict(cfg=dataclasses.asdict(cfg), batch=batch, T=T, n_envs=n_envs,
                            act_steps=20 if quick else 50, threads=threads, tune_malloc=tune_malloc))
    t = Table(f"Profile: where the time goes ({cfg.label()}, {threads} thread(s))",
              ["category", f"train step B={batch} T={T} ms", "%", f"acting step ({n_envs} envs) ms", "%",
               f"1 planning Langevin step ({n_envs} envs) ms", "%"])
    cats = list(r["train"]["categories_s"])
    tot = {k: sum(r[k]["categories_s"].values()) for k in ("train", "act", "plan")}
    for c in cats:
        vals = []
        for k in ("train", "act", "plan"):
            v = r[k]["categories_s"][c]
            vals += [v * 1e3, 100 * v / tot[k] if tot[k] else 0.0]
        t.add(c, *vals)
    t.notes.append("torch.profiler self time per operator, grouped by what it serves; % of the profiled wall time. "
                   "The UNet's Mish arithmetic (mul/add/div) counts as 'other elementwise'.")
    return [t], [r]


if __name__ == "__main__":
    cli(__doc__, tables)
