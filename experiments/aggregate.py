"""Merge the ``results.json`` of several ``examples/lpt_d4rl.py`` runs (e.g. seeds run side by side) into one table.

    python experiments/aggregate.py runs/a runs/b --out docs/results_umaze.md [--plot docs/figures/x.png]

Per method: mean and population std over seeds of each seed's mean score, the 95 %
bootstrap interval of the mean over seeds, the success rate, and the plan diagnostics
of LPT (mean over seeds).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from torchrl_lpt.eval import bootstrap_ci


def load(paths):
    per_seed, meta = {}, None
    for p in paths:
        payload = json.loads((Path(p) / "results.json").read_text())
        meta = meta or payload
        for seed, v in payload["per_seed"].items():
            if seed in per_seed:
                raise ValueError(f"seed {seed} appears in two runs ({p})")
            per_seed[seed] = v
    return per_seed, meta


def methods_of(per_seed: dict) -> list[str]:
    first = per_seed[min(per_seed, key=int)]
    return [m for m in first if isinstance(first[m], dict) and "score" in first[m]]


def plot(per_seed: dict, meta: dict, path) -> None:
    from torchrl_lpt.plots import score_intervals

    seeds = sorted(per_seed, key=int)
    methods = methods_of(per_seed)
    scores = [[per_seed[s][m]["score"] for s in seeds] for m in methods]
    score_intervals(methods, scores, [bootstrap_ci(x) for x in scores], path,
                    title=f"{meta['dataset']}, seeds {seeds}, {meta['episodes']} episodes per seed",
                    xlabel=meta["score_label"])


def table(per_seed: dict, meta: dict) -> str:
    seeds = sorted(per_seed, key=int)
    methods = methods_of(per_seed)
    lines = [f"{meta['dataset']}: {meta['score_label']}; seeds {seeds}; target y={meta['target_return']:g}; "
             f"{meta['episodes']} episodes per seed; {meta['train_steps']} LPT gradient steps", "",
             "| method | score mean ± std | 95 % CI (bootstrap over seeds) | success | per seed |",
             "| --- | --- | --- | --- | --- |"]
    for m in methods:
        scores = np.array([per_seed[s][m]["score"] for s in seeds])
        succ = [per_seed[s][m].get("success") for s in seeds]
        lo, hi = bootstrap_ci(scores)
        sr = "-" if any(x is None for x in succ) else f"{np.mean([np.mean(x) for x in succ]):.0%}"
        lines.append(f"| {m} | {scores.mean():.1f} ± {scores.std():.1f} | [{lo:.1f}, {hi:.1f}] | {sr} | "
                     + ", ".join(f"{x:.1f}" for x in scores) + " |")
    diags = [per_seed[s]["diagnostics"]["LPT"] for s in seeds if "diagnostics" in per_seed[s]]
    if diags:
        keys = ["info_gain", "info_gain_sq_error", "info_gain_future", "info_gain_other", "chain_distance_ratio", "energy_start",
                "energy_end", "plan_gain_top", "posterior_gain_top", "plan_return_pred", "top_posterior_return_pred",
                "plan_z0_norm", "posterior_z0_norm"]
        lines += ["", "| LPT diagnostic (held-out trajectories) | mean over seeds | per seed |", "| --- | --- | --- |"]
        for k in keys:
            vals = np.array([d.get(k, float("nan")) for d in diags], dtype=float)
            mean = np.nanmean(vals) if np.isfinite(vals).any() else float("nan")
            lines.append(f"| `{k}` | {mean:+.4g} | " + ", ".join(f"{x:.3g}" for x in vals) + " |")
    times = [per_seed[s].get("train_time_s") for s in seeds]
    lines += ["", f"LPT training wall time per seed: {min(times):.0f}-{max(times):.0f} s"]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", default=None, help="write the table (Markdown) here")
    p.add_argument("--plot", default=None, help="draw the scores (PNG) here")
    args = p.parse_args(argv)
    per_seed, meta = load(args.runs)
    text = table(per_seed, meta)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.plot:
        plot(per_seed, meta, args.plot)


if __name__ == "__main__":
    main()
