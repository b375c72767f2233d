"""Data-parallel training throughput: the default job's training with 1 process vs ``torchrun`` N processes.

    python -m benchmarks.bench_ddp [--steps 60] [--rounds 2] [--nproc 2]

The default job of ``examples/lpt_d4rl.py`` (maze2d-umaze, small profile, global batch 16,
its 90 % training split), ``train()`` for ``--steps`` steps, one thread per process. Each
measurement is a fresh launch (``python -m benchmarks.bench_ddp --worker``, alone or under
``torchrun --standalone``); the launches alternate 1, N, 1, N, ... so that a background
load drifting during the run hits both. Prints seconds per step, trajectories per second
and the N-process speed-up of each round; rank 0's ``TrainResult.wall_time`` is the clock
(the loop, the gathers of the chains at the end included; imports and data loading not).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from .common import ROOT, Table, machine_info


def _example():
    import importlib.util

    spec = importlib.util.spec_from_file_location("lpt_d4rl", ROOT / "examples" / "lpt_d4rl.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def worker(steps: int, out: Path) -> None:
    """Train the default job's config for ``steps`` steps; rank 0 writes ``{wall_s, steps, batch, world}``."""
    import torch

    torch.set_num_threads(1)
    from torchrl_lpt.train import train

    example = _example()
    args = example.parse_args([])
    dataset, dataset_id = example.load_dataset(args)
    dataset, _ = dataset.split(args.heldout_fraction, seed=0)  # as the example trains
    env_spec = dataset.metadata.get("eval_env_spec") or dataset.metadata.get("env_spec")
    cfg, _ = example.make_config(args, dataset_id, env_spec)
    result = train(dataset, cfg, steps=steps, seed=0, progress=False)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if int(os.environ.get("RANK", "0")) == 0:
        out.write_text(json.dumps({"wall_s": result.wall_time, "steps": steps, "batch": cfg.batch_size,
                                   "world": world, "loss_action": result.history[-1]["train/loss_action"]}))
    if world > 1:
        torch.distributed.destroy_process_group()


def launch(nproc: int, steps: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        launcher = [] if nproc == 1 else ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
                                          str(nproc)]
        cmd = [sys.executable, *launcher, "-m", "benchmarks.bench_ddp", "--worker", str(steps), str(out)]
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=3600)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
        return json.loads(out.read_text())


def main(argv=None) -> Table:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--nproc", type=int, default=2)
    p.add_argument("--worker", nargs=2, metavar=("STEPS", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(int(args.worker[0]), Path(args.worker[1]))
        return None
    table = Table(f"train(): 1 process vs torchrun {args.nproc} (default job, global batch 16, 1 thread each)",
                  ["round", "processes", "s / step", "trajectories / s", "speed-up vs 1", "last loss_action"])
    launch(1, 2)  # generates the dataset on first use, before any rank could race for it
    for r in range(args.rounds):
        one = launch(1, args.steps)
        many = launch(args.nproc, args.steps)
        for res in (one, many):
            table.add(r, res["world"], res["wall_s"] / res["steps"], res["steps"] * res["batch"] / res["wall_s"],
                      one["wall_s"] / res["wall_s"], res["loss_action"])
    info = machine_info(1)
    table.notes.append(f"{info['cpu']}, {info['logical_cpus']} logical CPUs, load average {info['loadavg_1_5_15']} "
                       f"at the end, {info['date']}; torch {info['torch']}")
    print(table.text())
    return table


if __name__ == "__main__":
    main()
