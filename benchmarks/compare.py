"""Regression guard: time the working tree against git refs, side by side in one run.

``python benchmarks/compare.py REF [REF ...] [--rounds 3] [--only train4,train16,train16v,plan1,plan16,act1,act16]``

Each ``REF`` is checked out into a temporary ``git worktree`` (removed at the end); the working tree is
measured as it is, uncommitted changes included. Every measurement is a fresh process
(:mod:`benchmarks.compare_worker`) with ``PYTHONPATH`` pointing at its tree, 1 torch thread, glibc malloc
tuned alike; the sides alternate within each round and the order rotates from round to round (A,B then
B,A), so that a change of load hits both. Reported: the median over rounds of each side's CPU and wall
time (training step at batch 4 and 16 of full-length trajectories, and at batch 16 of unequal lengths, a
locomotion replay dataset's (``train16v``: ``benchmarks.common.replay_lengths``), planning 1 and 16 envs,
acting 1 and 16 envs per call, its first
and last tenth of the episode) and peak RSS of the training processes, and ``REF / tree`` ratios
(above 1: the tree is cheaper) with their range over rounds. CPU time is the figure to trust on a shared
machine; the wall time shows the load.

The configuration is ``benchmarks.common.HOPPER`` (T = 1000, 3 layers, hidden 128, latent 4 x 128, UNet prior,
3 Langevin steps from noise, 32-step windows); ``--smoke`` runs a tiny model for the test suite (seconds).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/compare.py`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "benchmarks"

from benchmarks.common import HOPPER, ROOT, TINY, Table, machine_info  # noqa: E402

WORKER = Path(__file__).resolve().parent / "compare_worker.py"

# figure -> (worker task, spec); T, steps and repeats are filled in by `figures`
FIGURES = ("train4", "train16", "train16v", "plan1", "plan16", "act1", "act16")


def figures(smoke: bool) -> dict:
    from benchmarks.common import replay_lengths

    T, steps = (20, 20) if smoke else (1000, 1000)
    b16, n_var = (4, 1) if smoke else (16, 4)
    return {
        "train4": ("train", dict(batch=2 if smoke else 4, T=T, repeats=1 if smoke else 2, warmup=1)),
        "train16": ("train", dict(batch=b16, T=T, repeats=1, warmup=1)),
        # trajectories of unequal length (a locomotion replay dataset's, padded to the batch's longest: T here)
        "train16v": ("train", dict(batch=b16, T=T, repeats=n_var, warmup=1, lengths=replay_lengths(n_var, b16, T))),
        "plan1": ("plan", dict(n_envs=1, repeats=1 if smoke else 5)),
        "plan16": ("plan", dict(n_envs=4 if smoke else 16, repeats=1 if smoke else 2)),
        "act1": ("act", dict(n_envs=1, steps=steps)),
        "act16": ("act", dict(n_envs=4 if smoke else 16, steps=steps)),
    }


def checkout(ref: str, where: Path) -> Path:
    """``ref`` checked out (detached) into a new git worktree under ``where``."""
    sha = subprocess.run(["git", "rev-parse", "--verify", f"{ref}^{{commit}}"], cwd=ROOT, capture_output=True,
                         text=True)
    if sha.returncode != 0:
        raise SystemExit(f"compare.py: {ref!r} is not a commit of {ROOT}: {sha.stderr.strip()}")
    path = where / f"ref-{sha.stdout.strip()[:10]}"
    subprocess.run(["git", "worktree", "add", "--detach", "--quiet", str(path), sha.stdout.strip()], cwd=ROOT,
                   check=True)
    return path


def remove(path: Path) -> None:
    subprocess.run(["git", "worktree", "remove", "--force", str(path)], cwd=ROOT, capture_output=True)


def run_one(root: Path, task: str, spec: dict, timeout: float) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, str(WORKER), str(root), task, json.dumps(spec)]
    p = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"compare worker {task} {spec} in {root} failed:\n{p.stderr[-4000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("refs", nargs="+", metavar="REF", help="git refs to measure against the working tree")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    p.add_argument("--only", default=",".join(FIGURES), help=f"comma-separated subset of {FIGURES}")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--smoke", action="store_true", help="tiny model, short runs (for the test suite)")
    p.add_argument("--timeout", type=float, default=1800, help="seconds per measurement")
    p.add_argument("--out", default=None, help="also write the raw results and the table to OUT.json / OUT.md")
    a = p.parse_args(argv)
    only = [f for f in a.only.split(",") if f]
    unknown = set(only) - set(FIGURES)
    if unknown:
        p.error(f"unknown figures {sorted(unknown)}; choose from {FIGURES}")
    cfg = TINY if a.smoke else HOPPER
    jobs = {f: j for f, j in figures(a.smoke).items() if f in only}
    info0, t0 = machine_info(a.threads), time.time()
    # a `kill` (SIGTERM) ends the run through the `finally` below, which removes the temporary worktrees
    signal.signal(signal.SIGTERM, lambda *_: sys.exit("compare.py: terminated"))
    raw: dict = {}  # (side, figure) -> [result per round]
    with tempfile.TemporaryDirectory(prefix="lpt-compare-") as tmp:
        trees = {}
        try:
            for ref in a.refs:
                trees[ref] = checkout(ref, Path(tmp))
            trees["tree"] = ROOT
            sides = ["tree", *a.refs]
            for rnd in range(a.rounds):
                order = sides[rnd % len(sides):] + sides[:rnd % len(sides)]
                for fig, (task, spec) in jobs.items():
                    for side in order:
                        spec_ = dict(spec, cfg=dataclasses.asdict(cfg), threads=a.threads)
                        r = run_one(trees[side], task, spec_, a.timeout)
                        raw.setdefault(side, {}).setdefault(fig, []).append(r)
                        print(f"[{time.strftime('%H:%M:%S')}] round {rnd + 1} {fig} {side}: CPU {r['cpu_s']:.4g} s "
                              f"wall {r['wall_s']:.4g} s, load {os.getloadavg()[0]:.2f}", flush=True)
        finally:
            for ref, path in trees.items():
                if ref != "tree":
                    remove(path)
    table = ratio_table(raw, a.refs, jobs, a.rounds)
    info1 = machine_info(a.threads)
    header = (f"{info0['cpu']}, {info0['logical_cpus']} logical CPUs, torch {info0['torch']}, {a.threads} thread(s); "
              f"load {info0['loadavg_1_5_15']} at start, {info1['loadavg_1_5_15']} at end; {info0['date']}; "
              f"{(time.time() - t0) / 60:.1f} min; {cfg.label()}, latent {cfg.latent_shape}, "
              f"{'smoke' if a.smoke else 'hopper'} config")
    print(table.text())
    print(header)
    result = {"machine": info0, "machine_end": info1, "refs": a.refs, "rounds": a.rounds, "raw": raw,
              "table": table.rows, "header": header}
    if a.out:
        Path(a.out + ".json").write_text(json.dumps(result, indent=1))
        Path(a.out + ".md").write_text(f"{header}\n\n{table.markdown()}")
    return result


def ratio_table(raw: dict, refs: list, jobs: dict, rounds: int) -> Table:
    cols = ["figure", "metric", "tree"] + refs + [f"{r} / tree" for r in refs] + [f"{r} / tree per round" for r in refs]
    t = Table(f"Working tree vs {', '.join(refs)}: medians over {rounds} round(s), ratio above 1 = tree cheaper", cols)

    def med(side, fig, key, scale=1.0):
        return statistics.median(r[key] for r in raw[side][fig]) * scale

    def row(fig, key, label, scale):
        vals = [med(s, fig, key, scale) for s in ["tree", *refs]]
        ratios = [med(ref, fig, key) / med("tree", fig, key) for ref in refs]
        spans = []
        for ref in refs:
            per = [b[key] / a[key] for a, b in zip(raw["tree"][fig], raw[ref][fig])]
            spans.append(f"{min(per):.2f}-{max(per):.2f}x")
        t.add(fig, label, *vals, *[f"{x:.2f}x" for x in ratios], *spans)

    for fig, (task, spec) in jobs.items():
        if task == "train":
            row(fig, "cpu_s", f"CPU s / step (batch {spec['batch']})", 1.0)
            row(fig, "wall_s", "wall s / step", 1.0)
            row(fig, "peak_rss_mb", "peak RSS MB", 1.0)
        elif task == "plan":
            row(fig, "cpu_s", f"CPU s / plan ({spec['n_envs']} envs)", 1.0)
            row(fig, "wall_s", "wall s / plan", 1.0)
        else:
            row(fig, "cpu_s", f"CPU ms / call ({spec['n_envs']} envs)", 1e3)
            row(fig, "cpu_s_first", "CPU ms / call, first tenth of t", 1e3)
            row(fig, "cpu_s_last", "CPU ms / call, last tenth of t", 1e3)
            row(fig, "wall_s", "wall ms / call", 1e3)
    t.notes.append("each value a fresh process; sides alternate within a round, the order rotates across rounds; "
                   "'REF / tree per round' pairs the round's two processes")
    return t


if __name__ == "__main__":
    main()
