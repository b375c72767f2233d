"""Memory of a dataset on disk vs in memory: peak RSS of building and sampling the same replay buffer.

    python -m benchmarks.bench_memmap [--n-traj 3000] [--horizon 1000] [--batches 200]

Synthetic trajectories (lengths uniform in [horizon / 5, horizon], 17-d observations, 6-d
actions: hopper-sized rows, seeded), each measurement a fresh process:

* ``write``: :func:`~torchrl_lpt.data.memmap.write_memmap` streams them into a folder
  (two passes, 256 episodes at a time);
* ``memory``: :meth:`TrajectoryDataset.from_episodes` (the in-memory path of every reader),
  ``replay_buffer(16, "length", latent_shape=(4, 16))``, ``--batches`` samples;
* ``disk``: ``TrajectoryDataset.from_memmap`` of the folder, the same buffer, the
  same samples (a checksum of the sampled observations shows they are equal); also with 0 and
  10 batches, to show what opening the folder reads (nothing) and how the mapped pages grow.

Printed per row: peak RSS (``ru_maxrss``), and at the end the process's anonymous memory
(``RssAnon``: what it holds) and its file-backed mapped pages (``RssFile``: the trajectory rows
read so far, which the kernel may drop and read again). RSS above the first line's baseline
(an interpreter with torch and torchrl imported) is what the data costs. The kernel reads
around each page fault of a mapping, so random rows map much more of the file than they
hold (160 rows of 68 KB mapped ~120 MB of observations here): the file-backed part grows
towards the file's size as batches are drawn, but it is cache, not memory the process owns.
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


def _episodes(n_traj: int, horizon: int, seed: int = 0):
    import numpy as np

    from torchrl_lpt.data import Episode

    rng = np.random.default_rng(seed)
    for _ in range(n_traj):
        n = int(rng.integers(horizon // 5, horizon + 1))
        yield Episode(rng.normal(size=(n, 17)).astype(np.float32), rng.uniform(-1, 1, (n, 6)).astype(np.float32),
                      rng.normal(size=n), terminated=False)


def _status() -> dict:
    """``RssAnon`` / ``RssFile`` of this process in MB (Linux)."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("RssAnon", "RssFile"):
                out[key] = int(value.split()[0]) / 1024
    return out


def worker(task: str, folder: Path, spec: dict) -> dict:
    import resource

    import torch

    torch.set_num_threads(1)
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.data.memmap import write_memmap

    base = _status()
    n, horizon = spec["n_traj"], spec["horizon"]
    checksum = None
    if task == "write":
        write_memmap(folder, lambda: _episodes(n, horizon), source="synthetic")
    else:
        ds = TrajectoryDataset.from_episodes(list(_episodes(n, horizon)), source="synthetic") if task == "memory" \
            else TrajectoryDataset.from_memmap(folder)
        rb = ds.replay_buffer(16, sampler="length", latent_shape=(4, 16))
        torch.manual_seed(0)
        checksum = 0.0
        for _ in range(spec["batches"]):
            checksum += float(rb.sample()["observation"].double().sum())
    end = _status()
    return {"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "base_anon_mb": base["RssAnon"],
            "base_file_mb": base["RssFile"], "anon_mb": end["RssAnon"], "file_mb": end["RssFile"],
            "checksum": checksum}


def run(task: str, folder: Path, spec: dict) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.bench_memmap", "--worker", task, str(folder), json.dumps(spec)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=3600,
                          env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT)))
    if proc.returncode != 0:
        raise RuntimeError(f"{task} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> Table | None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-traj", type=int, default=3000)
    p.add_argument("--horizon", type=int, default=1000)
    p.add_argument("--batches", type=int, default=200)
    p.add_argument("--worker", nargs=3, metavar=("TASK", "FOLDER", "SPEC"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker[0], Path(args.worker[1]), json.loads(args.worker[2]))))
        return None
    spec = {"n_traj": args.n_traj, "horizon": args.horizon, "batches": args.batches}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "synthetic"
        results = {task: run(task, folder, spec) for task in ("write", "memory", "disk")}
        few = {b: run("disk", folder, {**spec, "batches": b}) for b in (0, 10)}
        size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) / 2**20
    base = results["memory"]["base_anon_mb"] + results["memory"]["base_file_mb"]
    table = Table(f"{args.n_traj} trajectories of up to {args.horizon} steps ({size:.0f} MB on disk), "
                  f"{args.batches} batches of 16 (length-proportional)", ["path", "peak RSS MB", "peak above baseline MB",
                                                   "RssAnon at end MB", "RssFile at end MB", "sample checksum"])
    table.add("baseline (imports)", base, 0.0, results["memory"]["base_anon_mb"], results["memory"]["base_file_mb"],
              "-")
    for task, label in (("write", "write_memmap (streaming)"), ("memory", "in memory (from_episodes)"),
                        ("disk", "on disk (from_memmap)")):
        r = results[task]
        table.add(label, r["peak_rss_mb"], r["peak_rss_mb"] - base, r["anon_mb"], r["file_mb"],
                  "-" if r["checksum"] is None else f"{r['checksum']:.6g}")
    for b, r in few.items():
        table.add(f"on disk, {b} batches", r["peak_rss_mb"], r["peak_rss_mb"] - base, r["anon_mb"], r["file_mb"], "-")
    info = machine_info(1)
    table.notes.append(f"{info['cpu']}, load average {info['loadavg_1_5_15']}, {info['date']}; torch {info['torch']}")
    print(table.text())
    return table


if __name__ == "__main__":
    main()
