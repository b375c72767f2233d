"""Hand-written backwards against what they replace, in the step each one serves.

Two kernels of the package have a custom ``torch.autograd.Function``: the blocked window attention
(:mod:`torchrl_lpt.modules.attention`) and the UNet prior's Mish (:mod:`torchrl_lpt.modules.prior`).
Each stays only while this benchmark shows it pays. Measured against
:mod:`benchmarks.reference`'s alternatives, swapped into the same model:

* attention: autograd differentiating the same blocked forward (``autograd``), and
  ``F.scaled_dot_product_attention`` on the blocks (``sdpa-blocks``), in a training step;
* Mish: ATen's ``F.mish`` (``aten``), in a training step and in planning (20 Langevin steps
  through the prior, where the prior is most of the cost).

``python -m benchmarks.bench_kernels [--quick] [--threads N]``. Each row is a fresh process.
"""
from __future__ import annotations

import dataclasses

from .common import HOPPER, HOPPER_SMALL, Table, cli, runner

TRAIN_VARIANTS = (("ours", {}), ("attention: autograd", {"attention": "autograd"}),
                  ("attention: sdpa-blocks", {"attention": "sdpa-blocks"}), ("mish: aten", {"mish": "aten"}))
PLAN_VARIANTS = (("ours", {}), ("mish: aten", {"mish": "aten"}))


def _label(cfg) -> str:
    return f"hidden {cfg.hidden}, {cfg.n_heads} head(s), latent {tuple(cfg.latent_shape)}, {cfg.label()}"


def tables(*, threads: int = 1, quick: bool = False, tune_malloc: bool = True, isolated: bool = True,
           train_cases=((HOPPER_SMALL, 430), (dataclasses.replace(HOPPER_SMALL, context_length=20), 1000)),
           batch: int = 16, plan_configs=(HOPPER, HOPPER_SMALL), n_envs: int = 16) -> tuple[list, list]:
    run, raw = runner(isolated), []
    common = dict(threads=threads, tune_malloc=tune_malloc)
    train = Table(f"Hand-written backwards in a training step (LPTLoss + backward + Adam), batch {batch}, "
                  f"{threads} thread(s)", ["model", "T", "kernels", "step wall s", "step CPU s", "peak RSS MB",
                                           "RSS over base MB", "CPU time vs ours", "peak RSS vs ours"])
    for cfg, T in train_cases:
        ours = None
        for name, kernels in TRAIN_VARIANTS:
            spec = dict(common, cfg=dataclasses.asdict(cfg), generator="ours", batch=batch, T=T,
                        repeats=1 if quick else 3, warmup=1, kernels=kernels)
            r = run("train", spec)
            raw.append(dict(spec, task="train", variant=name, **r))
            ours = ours or r
            train.add(_label(cfg), T, name, r["wall_s"], r["cpu_s"], r["peak_rss_mb"],
                      r["peak_rss_mb"] - r["base_rss_mb"], r["cpu_s"] / ours["cpu_s"],
                      r["peak_rss_mb"] / ours["peak_rss_mb"])
    train.notes.append("'vs ours' > 1: the alternative is slower / larger; the hand-written backward pays "
                       "where that ratio is clearly above 1 (>= 1.1).")
    plan = Table(f"Hand-written Mish backward in planning: z ~ p(z0 | y) for {n_envs} envs, {threads} thread(s)",
                 ["model", "kernels", "wall s", "CPU s", "CPU time vs ours"])
    for cfg in plan_configs:
        ours = None
        for name, kernels in PLAN_VARIANTS:
            spec = dict(common, cfg=dataclasses.asdict(cfg), n_envs=[n_envs], repeats=2 if quick else 5,
                        kernels=kernels)
            r = run("plan", spec)[str(n_envs)]
            raw.append(dict(spec, task="plan", variant=name, **r))
            ours = ours or r
            plan.add(_label(cfg), name, r["wall_s"], r["cpu_s"], r["cpu_s"] / ours["cpu_s"])
    plan.notes.append(f"{plan_configs[0].plan_steps} Langevin steps through the UNet prior (value and z0-gradient).")
    return [train, plan], raw


if __name__ == "__main__":
    cli(__doc__, tables)
