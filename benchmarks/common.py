"""Shared pieces of the benchmarks: the configuration, model builders, the measured closures (a training
step, an actor), the task table, timing, memory, machine info. The ``bench_*`` modules import this one
and never each other; :mod:`benchmarks.worker` runs one task of :data:`TASKS` in a fresh process.

Every measurement runs in a fresh Python process (:func:`run_isolated`) so that its
peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is its own, and reports
medians over repeats after a warm-up, both wall-clock and CPU (process) time:
on a shared machine the CPU time is the steadier of the two.
"""
from __future__ import annotations

import ctypes
import dataclasses
import importlib
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class ModelConfig:
    """The paper's / official code's hopper configuration (defaults) or a tiny one for smoke tests.

    ``attention_window=32`` is the official layout (each of the 3 layers sees 64 tokens =
    32 steps); ``None`` splits ``context_length`` over the layers so that the receptive
    field is exactly ``K`` steps (windows 22, 21, 21 for K = 64).
    """

    obs_dim: int = 11
    action_dim: int = 3
    latent_shape: tuple = (4, 128)  # 4 latent tokens of the hidden size, as the official code
    context_length: int = 64
    hidden: int = 128
    n_layers: int = 3
    n_heads: int = 1
    attention_window: int | None = 32
    max_timestep: int = 1000
    langevin_steps: int = 3  # official training: 3 steps per batch
    plan_steps: int = 20  # official evaluation: 20 steps through the prior
    unet_dim: int = 16
    unet_mults: tuple = (1, 2, 4, 8)

    def label(self) -> str:
        if self.attention_window is None:
            return f"K={self.context_length} split"
        return f"w={self.attention_window}/layer"


HOPPER = ModelConfig()
HOPPER_SPLIT = dataclasses.replace(HOPPER, attention_window=None)
# examples/lpt_d4rl.py's CPU profile (--profile small) of the hopper preset: 64 wide, 4 heads, 16-d latent
# tokens, 4 Langevin steps, K = 64 split over the 3 layers (windows 22, 21, 21)
HOPPER_SMALL = ModelConfig(hidden=64, n_heads=4, latent_shape=(4, 16), attention_window=None, langevin_steps=4)
TINY = ModelConfig(obs_dim=3, action_dim=2, latent_shape=(2, 8), context_length=6, hidden=16, n_layers=2,
                   attention_window=None, max_timestep=64, langevin_steps=2, plan_steps=3, unet_dim=4,
                   unet_mults=(1, 2))


def config_from_dict(d: dict) -> ModelConfig:
    d = dict(d)
    d["latent_shape"], d["unet_mults"] = tuple(d["latent_shape"]), tuple(d["unet_mults"])
    return ModelConfig(**d)


def setup(threads: int, tune_malloc: bool | str = True) -> None:
    """Per-process set-up: thread count and (optionally) glibc malloc tuning.

    Tuning keeps freed memory in the process instead of returning it to the OS, so the
    large activations of a training step are not page-faulted in again at every step
    (what jemalloc/tcmalloc do; worth ~10-40% on big tensors here). Applied equally to
    every implementation measured. ``"release"``: the opposite, for memory figures (big blocks go back
    to the OS when freed, so the peak RSS is the live tensors' peak, not the heap's).
    """
    import torch

    torch.set_num_threads(threads)
    if tune_malloc and sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL("libc.so.6")
            if tune_malloc == "release":  # every block over 1 MiB mmapped and given back when freed:
                libc.mallopt(-3, 1 << 20)  # RSS follows the live tensors (page faults cost time)
            else:
                libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD: serve big blocks from the heap
                libc.mallopt(-1, (1 << 31) - 1)  # M_TRIM_THRESHOLD: do not give them back
        except OSError:
            pass


def lpt_config(cfg: ModelConfig):
    """``cfg`` as the package's :class:`~torchrl_lpt.config.LPTConfig` and a dataset spec (no normalisation),
    for :func:`torchrl_lpt.factory.make_lpt_modules`: the benchmarks build the model the library builds."""
    import torch

    from torchrl_lpt.config import LPTConfig

    n_z, d_z = cfg.latent_shape
    lpt = LPTConfig(n_layers=cfg.n_layers, n_heads=cfg.n_heads, hidden=cfg.hidden, context_length=cfg.context_length,
                    latent_tokens=n_z, latent_dim=d_z, max_timestep=cfg.max_timestep, prior="unet",
                    unet_dim=cfg.unet_dim, unet_dim_mults=tuple(cfg.unet_mults), action_bound=1.0,
                    action_std=1.0, latent_init="gpt", langevin_steps=cfg.langevin_steps,
                    langevin_steps_persistent=cfg.langevin_steps, plan_langevin_steps=cfg.plan_steps)
    spec = {"obs_dim": cfg.obs_dim, "action_dim": cfg.action_dim, "discrete": False,
            "obs_loc": torch.zeros(cfg.obs_dim), "obs_scale": torch.ones(cfg.obs_dim),
            "return_loc": 0.0, "return_scale": 1.0}
    return lpt, spec


def build_model(cfg: ModelConfig, *, generator: str = "ours"):
    """``(prior, generator TensorDictModule, return head)`` of ``cfg``, from the package's factory.

    ``generator``: ``"ours"`` (the package's blocked, cached model), ``"dense-sdpa"`` /
    ``"dense-explicit"`` (:class:`~benchmarks.reference.DenseReferenceGenerator` with the
    same parameters).
    """
    import torch
    from tensordict.nn import TensorDictModule

    from torchrl_lpt.factory import make_lpt_modules

    from .reference import DenseReferenceGenerator

    if generator != "ours" and not generator.startswith("dense-"):
        raise ValueError(f"unknown generator {generator!r}")
    torch.manual_seed(0)
    lpt, spec = lpt_config(cfg)
    prior, generator_module, head = make_lpt_modules(spec, lpt, attention_window=cfg.attention_window)
    if generator.startswith("dense-"):
        gen = DenseReferenceGenerator(generator_module.module, attention=generator.split("-", 1)[1])
        generator_module = TensorDictModule(gen, ["observation", "action", "z"], ["action_pred"])
    return prior, generator_module, head


def trajectory_batch(cfg: ModelConfig, batch: int, T: int, seed: int = 0):
    """Random full-length trajectories ``[batch, T]`` with returns and a mask (no chains: Langevin from noise)."""
    import torch
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": torch.randn(batch, T, cfg.obs_dim, generator=g),
        "action": torch.rand(batch, T, cfg.action_dim, generator=g) * 2 - 1,
        "return": torch.randn(batch, generator=g),
        "mask": torch.ones(batch, T, dtype=torch.bool),
    }, [batch])


def replay_lengths(batches: int, batch: int, T: int = 1000, seed: int = 0) -> list[list[int]]:
    """Valid lengths ``[batches][batch]`` of training batches from a locomotion replay dataset: the shape of our
    walker2d-medium-replay (1 498 trajectories, lengths mean 164, std 150, 20 truncated at 1 000; here 8 +
    exponential(150) capped at ``T``, 1.3 % at ``T``), drawn in proportion to length as
    :class:`~torchrl_lpt.data.sampling.LengthProportionalSampler` draws them (padded to the longest: ~2.6x the
    valid steps)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    pool = np.minimum(T, 8 + rng.exponential(150 * T / 1000, 1500)).astype(int)
    pool[:20] = T
    p = pool / pool.sum()
    return [pool[rng.choice(len(pool), batch, p=p)].tolist() for _ in range(batches)]


def train_step(cfg: ModelConfig, generator: str, batch: int, T: int, bf16: bool = False,
               langevin_chunk: int | None = None, activation_checkpoint: bool = False):
    """A closure running one training step of ``cfg`` on a fixed random batch ``[batch, T]`` (the loss as
    ``TrainingRun`` has it: no ``energy_after``), optionally with the memory options of ``LPTConfig``."""
    import torch

    from torchrl_lpt import LPTLoss

    prior, gen, head = build_model(cfg, generator=generator)
    if activation_checkpoint:
        gen.module.activation_checkpoint = True
    loss = LPTLoss(prior, gen, head, langevin_steps=cfg.langevin_steps,
                   langevin_steps_persistent=cfg.langevin_steps,
                   **({"langevin_chunk": langevin_chunk} if langevin_chunk else {}))
    loss.select_out_keys(*(k for k in loss.out_keys if k != "energy_after"))  # TrainingRun's outputs
    opt = torch.optim.Adam(loss.parameters(), lr=1e-4)
    td = trajectory_batch(cfg, batch, T)

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = loss(td)
        opt.zero_grad()
        (out["loss_action"] + out["loss_return"]).backward()
        opt.step()

    return step


def make_actor(cfg: ModelConfig, *, kv_cache: bool = True, plan_steps: int | None = None):
    from torchrl_lpt.actor import LPTActor

    prior, gen, head = build_model(cfg)
    return LPTActor(prior, gen, head, target_return=1.0, kv_cache=kv_cache,
                    langevin_steps=cfg.plan_steps if plan_steps is None else plan_steps).eval()


def measure(fn, *, repeats: int, warmup: int = 1) -> dict:
    """Run ``fn`` ``warmup`` times, then ``repeats`` times; medians of wall and CPU seconds."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return {"wall_s": statistics.median(wall), "cpu_s": statistics.median(cpu), "repeats": repeats,
            "wall_all_s": wall}


def rss_mb() -> float:
    """Current resident set size in MB (Linux ``/proc``; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return 0.0


def peak_rss_mb() -> float:
    """Peak RSS of this process so far, MB (``ru_maxrss`` is KB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_isolated(task: str, spec: dict, *, timeout: float = 1800) -> dict:
    """Run ``benchmarks.worker`` ``task`` with ``spec`` in a fresh interpreter; returns its JSON result."""
    cmd = [sys.executable, "-m", "benchmarks.worker", task, json.dumps(spec)]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark worker {task} {spec} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# Worker tasks, by name -> "module:function" (resolved on use, so that no bench_* module imports another).
TASKS: dict[str, str] = {
    "train": "benchmarks.bench_train:measure_train",
    "plan": "benchmarks.bench_act:measure_plan",
    "act": "benchmarks.bench_act:measure_act",
    "full_history": "benchmarks.bench_act:measure_full_history",
    "profile": "benchmarks.bench_profile:measure_profile",
}


def run_task(task: str, spec: dict) -> dict:
    """Run worker task ``task`` (a key of :data:`TASKS`) in this process; returns its result dict.

    ``spec["kernels"]``, if given, swaps kernels of the model for the task (:func:`reference.swapped_kernels`).
    """
    if task not in TASKS:
        raise SystemExit(f"unknown task {task!r}; expected one of {sorted(TASKS)}")
    module, function = TASKS[task].split(":")
    from .reference import swapped_kernels

    with swapped_kernels(**spec.get("kernels", {})):  # e.g. {"attention": "autograd"} (bench_kernels)
        return getattr(importlib.import_module(module), function)(spec)


def runner(isolated: bool):
    """``run(task, spec) -> dict``: in a fresh interpreter (:func:`run_isolated`, its own peak RSS) or, for
    smoke tests, in this process after :func:`setup`."""
    def run(task, spec):
        if isolated:
            return run_isolated(task, spec)
        setup(spec.get("threads", 1), spec.get("tune_malloc", True))
        return run_task(task, spec)

    return run


def machine_info(threads: int) -> dict:
    import torch

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {
        "cpu": cpu, "logical_cpus": os.cpu_count(), "threads": threads,
        "torch": torch.__version__, "python": platform.python_version(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "loadavg_1_5_15": [round(x, 2) for x in load],
        "cuda": torch.cuda.is_available(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


@dataclass
class Table:
    """A titled table that prints as text and as Markdown."""

    title: str
    columns: list
    rows: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def add(self, *row) -> None:
        self.rows.append([_fmt(x) for x in row])

    def text(self) -> str:
        widths = [max(len(str(c)), *(len(r[i]) for r in self.rows)) if self.rows else len(str(c))
                  for i, c in enumerate(self.columns)]
        line = lambda cells: "  ".join(str(c).ljust(w) for c, w in zip(cells, widths))  # noqa: E731
        out = [f"== {self.title} ==", line(self.columns), line("-" * w for w in widths)]
        out += [line(r) for r in self.rows] + [f"  {n}" for n in self.notes]
        return "\n".join(out)

    def markdown(self) -> str:
        out = [f"### {self.title}", "", "| " + " | ".join(map(str, self.columns)) + " |",
               "|" + "---|" * len(self.columns)]
        out += ["| " + " | ".join(r) + " |" for r in self.rows]
        if self.notes:
            out += [""] + [f"* {n}" for n in self.notes]
        return "\n".join(out) + "\n"


def _fmt(x) -> str:
    if isinstance(x, float):
        if x != x:
            return "-"
        if abs(x) >= 100:
            return f"{x:.0f}"
        if abs(x) >= 10:
            return f"{x:.1f}"
        if abs(x) >= 0.1:
            return f"{x:.2f}"
        return f"{x:.3g}"
    return str(x)


def cli(doc: str, tables_fn) -> None:
    """A benchmark script's command line: ``--threads N --quick``, then print every table of ``tables_fn``."""
    import argparse

    p = argparse.ArgumentParser(description=doc)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true")
    a = p.parse_args()
    for t in tables_fn(threads=a.threads, quick=a.quick)[0]:
        print(t.text())
