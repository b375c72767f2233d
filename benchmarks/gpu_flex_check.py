"""The CUDA path on a GPU: flex_attention vs the blocked kernel -- equality (forward *and* backward) and speed.

    python -m benchmarks.gpu_flex_check            # ~3-5 min on one GPU, most of it torch.compile
    python -m benchmarks.gpu_flex_check --quick    # one length, fewer repeats

What the CPU cannot check (torch 2.13 has no CPU backward for flex_attention), on the paper's
hopper model (3 layers, hidden 128, T = 1000 steps, both window layouts):

1. forward and every parameter / input gradient of the generator, flex vs blocked, float32
   (tolerance 1e-4 relative) and under bf16 autocast (5e-2, bf16 rounding);
2. several trajectory lengths (the compiled kernel pads them to multiples of 128 tokens);
3. seconds per training step (``LPTLoss`` Langevin + MLE + backward + Adam) for blocked / flex,
   float32 / bf16, the compile time of the first flex step reported apart.

Prints one table and exits 1 when an equality fails. Nothing here has run yet: no GPU was
available when it was written (docs/scaling.md).
"""
from __future__ import annotations

import argparse
import sys
import time

import torch

from .common import HOPPER, HOPPER_SPLIT, build_model, trajectory_batch


def _generators(cfg, device):
    """The same hopper generator twice: ``attention="blocked"`` and ``"flex"``."""
    _, blocked, _ = build_model(cfg)
    blocked = blocked.module.to(device)
    flex = type(blocked)(cfg.obs_dim, cfg.action_dim, latent_shape=cfg.latent_shape,
                         context_length=cfg.context_length, hidden=cfg.hidden, n_layers=cfg.n_layers,
                         n_heads=cfg.n_heads, attention_window=cfg.attention_window, max_timestep=cfg.max_timestep,
                         action_low=-1.0, action_high=1.0, attention="flex").to(device)
    flex.load_state_dict(blocked.state_dict())
    for layer in blocked.blocks:
        layer.attn.backend = "blocked"
    return blocked.eval(), flex.eval()


def check_equal(cfg, T: int, device, bf16: bool) -> tuple[float, bool]:
    """Largest relative difference over the output and all gradients; whether it is within tolerance."""
    blocked, flex = _generators(cfg, device)
    g = torch.Generator(device="cpu").manual_seed(T)
    obs = torch.randn(4, T, cfg.obs_dim, generator=g).to(device)
    act = (torch.rand(4, T, cfg.action_dim, generator=g) * 2 - 1).to(device)
    z0 = torch.randn(4, *cfg.latent_shape, generator=g).to(device)
    results = []
    for gen in (blocked, flex):
        z = z0.clone().requires_grad_(True)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            out = gen(obs, act, z)
        loss = out.float().pow(2).mean()
        grads = torch.autograd.grad(loss, [z, *gen.parameters()], allow_unused=True)
        results.append([out.float()] + [x.float() for x in grads if x is not None])
    worst = 0.0
    for a, b in zip(*results):
        worst = max(worst, float((a - b).abs().max() / b.abs().max().clamp_min(1e-12)))
    return worst, worst < (5e-2 if bf16 else 1e-4)


def step_time(cfg, attention: str, T: int, batch: int, bf16: bool, repeats: int, device) -> tuple[float, float]:
    """(seconds of the first step, median seconds per step after it) of one LPT training step."""
    from torchrl_lpt import LPTLoss

    prior, gen, head = build_model(cfg)
    for layer in gen.module.blocks:
        layer.attn.backend = attention
    loss = LPTLoss(prior, gen, head, langevin_steps=cfg.langevin_steps,
                   langevin_steps_persistent=cfg.langevin_steps).to(device)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-4)
    td = trajectory_batch(cfg, batch, T).to(device)

    def step():
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            out = loss(td)
        opt.zero_grad()
        (out["loss_action"] + out["loss_return"]).backward()
        opt.step()
        torch.cuda.synchronize()

    t0 = time.perf_counter()
    step()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return first, sorted(times)[len(times) // 2]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("no CUDA device: this check needs a GPU (the CPU equality test is tests/core/test_flex_attention.py)")
        return 2
    device = torch.device("cuda")
    print(f"device {torch.cuda.get_device_name()}, torch {torch.__version__}")
    ok = True
    lengths = (1000,) if args.quick else (37, 300, 1000)
    print("\n| layout | T | dtype | max rel. diff (output, z and parameter grads) | ok |\n| --- | --- | --- | --- | --- |")
    for cfg in (HOPPER, HOPPER_SPLIT):
        for T in lengths:
            for bf16 in (False, True):
                worst, good = check_equal(cfg, T, device, bf16)
                ok &= good
                print(f"| {cfg.label()} | {T} | {'bf16' if bf16 else 'fp32'} | {worst:.2e} | {'yes' if good else 'NO'} |")
    repeats = 5 if args.quick else 20
    print("\n| layout | attention | dtype | first step s (compile) | s / step (median) | vs blocked fp32 |"
          "\n| --- | --- | --- | --- | --- | --- |")
    for cfg in (HOPPER, HOPPER_SPLIT):
        base = None
        for attention in ("blocked", "flex"):
            for bf16 in (False, True):
                first, median = step_time(cfg, attention, 1000, 16, bf16, repeats, device)
                base = base or median
                print(f"| {cfg.label()} | {attention} | {'bf16' if bf16 else 'fp32'} | {first:.1f} | {median:.4f} "
                      f"| {base / median:.2f}x |")
    print("\nall equal" if ok else "\nMISMATCH: flex differs from the blocked kernel")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
