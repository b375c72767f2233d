"""Training throughput: one full ``LPTLoss`` step (Langevin posterior + MLE terms) + backward + Adam step.

``python -m benchmarks.bench_train [--quick] [--threads N]`` prints the table; ``run.py`` calls
:func:`table` and :func:`scaling_table`. Each row is a fresh process (so its peak RSS is its own).
"""
from __future__ import annotations

import argparse
import dataclasses

from .common import HOPPER, HOPPER_SPLIT, ModelConfig, Table, measure, peak_rss_mb, rss_mb, runner, train_step


def measure_train(spec: dict) -> dict:
    """Worker task: ``spec`` = cfg, generator, batch, T, repeats, warmup[, bf16]."""
    from .common import config_from_dict

    cfg = config_from_dict(spec["cfg"])
    step = train_step(cfg, spec["generator"], spec["batch"], spec["T"], spec.get("bf16", False),
                      spec.get("langevin_chunk"), spec.get("activation_checkpoint", False))
    base = rss_mb()
    res = measure(step, repeats=spec["repeats"], warmup=spec["warmup"])
    res.update(peak_rss_mb=peak_rss_mb(), base_rss_mb=base)
    steps = spec["batch"] * spec["T"]
    res.update(env_steps_per_s=steps / res["wall_s"], env_steps_per_cpu_s=steps / res["cpu_s"],
               traj_per_s=spec["batch"] / res["wall_s"])
    return res


def _row(table: Table, name: str, cfg: ModelConfig, batch: int, r: dict, ref: dict | None):
    ratio = (ref["wall_s"] / r["wall_s"], ref["cpu_s"] / r["cpu_s"]) if ref else (float("nan"),) * 2
    table.add(name, cfg.label(), batch, r["wall_s"], r["cpu_s"], r["env_steps_per_s"], r["traj_per_s"],
              r["peak_rss_mb"], r["peak_rss_mb"] - r["base_rss_mb"], *ratio)


def table(*, threads: int = 1, quick: bool = False, tune_malloc: bool = True, isolated: bool = True,
          configs=(HOPPER, HOPPER_SPLIT), batches=(4, 16), T: int = 1000) -> tuple[Table, list]:
    """Ours (both window layouts) vs the dense references, batch 4 and 16, at ``T`` steps."""
    cols = ["implementation", "windows", "batch", "step wall s", "step CPU s", "env-steps/s", "traj/s",
            "peak RSS MB", "RSS over base MB", "speed-up (wall)", "speed-up (CPU)"]
    t = Table(f"Training step (LPTLoss + backward + Adam), T={T}, {threads} thread(s)", cols)
    raw = []
    run = runner(isolated)
    for batch in batches:
        reps = 1 if quick else (3 if batch <= 4 else 2)
        common = dict(batch=batch, T=T, repeats=reps, warmup=1, threads=threads, tune_malloc=tune_malloc)
        # The dense cost does not depend on the window (the mask is a dense [2T, 2T] either way),
        # so the reference runs once per batch size, with the official layout.
        dense_kinds = ["dense-sdpa"] + (["dense-explicit"] if batch <= 4 and not quick else [])
        refs = {}
        for kind in dense_kinds:
            refs[kind] = run("train", dict(common, cfg=dataclasses.asdict(configs[0]), generator=kind))
            raw.append(dict(common, generator=kind, cfg=configs[0].label(), **refs[kind]))
        for kind in dense_kinds:
            _row(t, f"reference {kind}", configs[0], batch, refs[kind], None)
        for cfg in configs:
            r = run("train", dict(common, cfg=dataclasses.asdict(cfg), generator="ours"))
            raw.append(dict(common, generator="ours", cfg=cfg.label(), **r))
            _row(t, "ours (vs dense-sdpa)", cfg, batch, r, refs["dense-sdpa"])
            if "dense-explicit" in refs:
                _row(t, "ours (vs dense-explicit)", cfg, batch, r, refs["dense-explicit"])
        if batch <= 4 and not quick:
            r = run("train", dict(common, cfg=dataclasses.asdict(configs[0]), generator="ours", bf16=True))
            raw.append(dict(common, generator="ours-bf16", cfg=configs[0].label(), **r))
            _row(t, "ours + bf16 autocast (opt-in)", configs[0], batch, r, refs["dense-sdpa"])
    t.notes += [
        "dense-sdpa: same model, F.scaled_dot_product_attention with the dense [2T,2T] mask (fused kernel, "
        "O(T^2) time); dense-explicit: softmax(masked q k^T) v with the scores in memory, as the official code.",
        f"each row a fresh process; median of repeats after 1 warm-up; {threads} thread(s); Langevin "
        f"N={configs[0].langevin_steps} from noise, latent {configs[0].latent_shape}, UNet prior; "
        f"malloc tuned: {tune_malloc}.",
        "peak RSS: ru_maxrss of the process (includes ~0.4 GB of Python/torch); 'over base': minus the RSS "
        "before the first step.",
        "bf16 autocast changes numerics (not the default); the speed-up column compares it with the fp32 "
        "dense-sdpa reference.",
    ]
    return t, raw


def memory_table(*, threads: int = 1, quick: bool = False, isolated: bool = True, cfg: ModelConfig = HOPPER,
                 batch: int = 16, T: int = 1000, chunk: int = 4, tune_malloc: bool = True) -> tuple[Table, list]:
    """Peak RSS and CPU time per training step with ``LPTConfig``'s memory options (``langevin_chunk``,
    ``activation_checkpoint``), under the speed-tuned allocator and under one that gives memory back
    (the table sets both itself: ``tune_malloc``, the other sections' setting, is not read)."""
    t = Table(f"Memory: training step, batch {batch}, T={T}, {cfg.label()}, {threads} thread(s)",
              ["options", "allocator", "step CPU s", "peak RSS MB", "RSS over base MB", "CPU vs default"])
    raw, run = [], runner(isolated)
    cases = [("default", {}), (f"langevin_chunk={chunk}", dict(langevin_chunk=chunk)),
             ("activation_checkpoint", dict(activation_checkpoint=True)),
             (f"langevin_chunk={chunk} + activation_checkpoint", dict(langevin_chunk=chunk, activation_checkpoint=True))]
    ref = None
    allocators = ((True, "keeps freed memory (speed)"), ("release", "gives it back (memory)")) if isolated \
        else ((False, "as the process has it"),)  # in-process (smoke): leave this interpreter's malloc alone
    for malloc, label in allocators:
        for name, options in cases if malloc != "release" else cases[::3]:
            spec = dict(cfg=dataclasses.asdict(cfg), generator="ours", batch=batch, T=T, repeats=1 if quick else 2,
                        warmup=1, threads=threads, tune_malloc=malloc, **options)
            r = run("train", spec)
            ref = ref or r
            raw.append(dict(spec, cfg=cfg.label(), **r))
            t.add(name, label, r["cpu_s"], r["peak_rss_mb"], r["peak_rss_mb"] - r["base_rss_mb"],
                  r["cpu_s"] / ref["cpu_s"])
    t.notes += ["each row a fresh process; peak RSS: ru_maxrss, after a warm-up step and the timed ones (the "
                "heap's peak when freed memory is kept); the options do not change the maths (tests/core/"
                "test_core_loss.py)."]
    return t, raw


def scaling_table(*, threads: int = 1, quick: bool = False, tune_malloc: bool = True, isolated: bool = True,
                  cfg: ModelConfig = HOPPER, batch: int = 4, lengths=(250, 500, 1000, 2000, 4000),
                  dense_lengths=()) -> tuple[Table, list]:
    """Step time and peak memory against ``T``: linear for ours, quadratic for the dense reference."""
    t = Table(f"Scaling with trajectory length, batch {batch}, {cfg.label()}, {threads} thread(s)",
              ["implementation", "T", "step wall s", "step CPU s", "CPU s / 1000 steps", "vs T=1000 (CPU)",
               "peak RSS MB", "RSS over base MB"])
    raw, run = [], runner(isolated)
    results = {}
    for kind, Ts in (("ours", lengths), ("dense-sdpa", dense_lengths)):
        for T in Ts:
            spec = dict(cfg=dataclasses.asdict(cfg), generator=kind, batch=batch, T=T, repeats=1 if quick else 2,
                        warmup=1, threads=threads, tune_malloc=tune_malloc)
            results[kind, T] = r = run("train", spec)
            raw.append(dict(spec, cfg=cfg.label(), **r))
    for kind, Ts in (("ours", lengths), ("dense-sdpa", dense_lengths)):
        for T in Ts:
            r = results[kind, T]
            base = results.get((kind, 1000))
            t.add(kind, T, r["wall_s"], r["cpu_s"], r["cpu_s"] / T * 1000,
                  r["cpu_s"] / base["cpu_s"] if base else float("nan"), r["peak_rss_mb"],
                  r["peak_rss_mb"] - r["base_rss_mb"])
    t.notes.append("linear: CPU s / 1000 steps stays flat (it falls where the fixed costs -- UNet prior, "
                   "optimizer -- weigh more); dense: grows with T. Target: T=4000 <= 4.5x T=1000.")
    return t, raw


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--no-malloc-tuning", action="store_true")
    a = p.parse_args()
    print(table(threads=a.threads, quick=a.quick, tune_malloc=not a.no_malloc_tuning)[0].text())
    print(scaling_table(threads=a.threads, quick=a.quick, tune_malloc=not a.no_malloc_tuning)[0].text())
