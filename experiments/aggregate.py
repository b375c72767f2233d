"""Merge the ``results.json`` of several ``examples/lpt_d4rl.py`` runs (e.g. seeds run side by side) into one table.

    python experiments/aggregate.py runs/a runs/b --out docs/results_umaze.md [--plot docs/figures/x.png]
    python experiments/aggregate.py runs/lpt_new:LPT,LPT-EI runs/baselines:DT-final,BC   # methods from each run

A ``RUN`` may be a glob (``runs/umaze/s*:LPT,LPT-EI``, quoted or not), expanded here.
``RUN:M1,M2`` takes only those methods of a run (with ``LPT`` come its diagnostics and training
time), so that one seed's methods can come from several runs on the same data (e.g. a new LPT
setting next to baselines trained before); a method of one seed in two runs is an error.

Per method: mean and population std over seeds of each seed's mean score, the 95 %
bootstrap interval of the mean over seeds, the success rate, and the plan diagnostics
of LPT (mean over seeds).
"""
from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np

from torchrl_lpt.eval import bootstrap_ci


LPT_EXTRAS = ("diagnostics", "train_time_s")  # per-seed entries that belong to LPT's run


def parse_run(spec) -> tuple[Path, list[str] | None]:
    """``"DIR"`` -> ``(DIR, None)`` (every method); ``"DIR:M1,M2"`` -> ``(DIR, ["M1", "M2"])``."""
    spec = str(spec)
    if not (Path(spec) / "results.json").exists() and ":" in spec:
        path, methods = spec.rsplit(":", 1)
        return Path(path), [m.strip() for m in methods.split(",") if m.strip()]
    return Path(spec), None


def expand(specs) -> list[tuple[Path, list[str] | None]]:
    """:func:`parse_run` of each spec, a glob in its run part expanded (sorted): ``RUN/s*:LPT,LPT-EI`` is every
    ``RUN/s*`` that holds a ``results.json`` (the shell leaves such a word alone: no file is named
    ``s*:LPT,LPT-EI``). A pattern that matches no run is an error."""
    out = []
    for spec in specs:
        path, wanted = parse_run(spec)
        if not (path / "results.json").exists() and glob.has_magic(str(path)):
            matches = sorted(Path(m) for m in glob.glob(str(path)) if (Path(m) / "results.json").is_file())
            if not matches:
                raise ValueError(f"{spec}: no run (a folder with a results.json) matches {str(path)!r}")
            out += [(m, wanted) for m in matches]
        else:
            out.append((path, wanted))
    return out


def load(specs):
    """Merge the runs' per-seed results: ``(per_seed, meta)``; ``meta`` is the first run's payload."""
    per_seed, meta, datasets = {}, None, set()
    for path, wanted in expand(specs):
        payload = json.loads((path / "results.json").read_text())
        meta = meta or payload
        datasets.add(payload["dataset"])
        for seed, v in payload["per_seed"].items():
            have = [m for m in v if isinstance(v[m], dict) and "score" in v[m]]
            missing = sorted(set(wanted or []) - set(have))
            if missing:
                raise ValueError(f"{path}: seed {seed} has no method {missing}; it has {have}")
            take = have if wanted is None else wanted
            merged = per_seed.setdefault(seed, {})
            for m in take + ([k for k in LPT_EXTRAS if k in v] if "LPT" in take else []):
                if m in merged:
                    raise ValueError(f"seed {seed} of {m} appears in two runs ({path}); take methods with RUN:M1,M2")
                merged[m] = v[m]
    if len(datasets) > 1:
        raise ValueError(f"the runs are on different datasets: {sorted(datasets)}")
    return per_seed, meta


def methods_of(per_seed: dict) -> list[str]:
    """The methods every seed has, in the first seed's order."""
    first = per_seed[min(per_seed, key=int)]
    return [m for m in first if isinstance(first[m], dict) and "score" in first[m]
            and all(m in v for v in per_seed.values())]


def seed_label(seeds: list) -> str:
    """'seeds 0-9' for a run of consecutive seeds, else 'seeds 0, 2, 5' (a figure title that fits)."""
    ints = [int(s) for s in seeds]
    if len(ints) > 2 and ints == list(range(ints[0], ints[-1] + 1)):
        return f"seeds {ints[0]}-{ints[-1]}"
    return "seeds " + ", ".join(str(s) for s in ints)


def plot(per_seed: dict, meta: dict, path) -> None:
    from torchrl_lpt.plots import score_intervals

    seeds = sorted(per_seed, key=int)
    methods = methods_of(per_seed)
    scores = [[per_seed[s][m]["score"] for s in seeds] for m in methods]
    score_intervals(methods, scores, [bootstrap_ci(x) for x in scores], path,
                    title=f"{meta['dataset']}, {seed_label(seeds)}, {meta['episodes']} episodes per seed",
                    xlabel=meta["score_label"])


def table(per_seed: dict, meta: dict) -> str:
    seeds = sorted(per_seed, key=int)
    methods = methods_of(per_seed)
    partial = sorted({m for v in per_seed.values() for m in v if isinstance(v[m], dict) and "score" in v[m]}
                     - set(methods))
    lines = [f"{meta['dataset']}: {meta['score_label']}; seeds {seeds}; target y={meta['target_return']:g}; "
             f"{meta['episodes']} episodes per seed; {meta['train_steps']} LPT gradient steps"
             + (f"; left out, not in every seed: {', '.join(partial)}" if partial else ""), "",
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
        keys = ["info_gain", "info_gain_sq_error", "info_gain_future", "info_gain_other", "chain_distance_ratio",
                "energy_start", "energy_end", "plan_gain_top", "plan_gain_top_matched", "posterior_gain_top_other",
                "posterior_gain_top", "plan_return_pred", "top_posterior_return_pred", "plan_z0_norm",
                "posterior_z0_norm"]
        lines += ["", "| LPT diagnostic (held-out trajectories) | mean over seeds | 95 % CI | per seed |",
                  "| --- | --- | --- | --- |"]
        for k in keys:
            vals = np.array([d.get(k, float("nan")) for d in diags], dtype=float)
            if not np.isfinite(vals).any():  # a figure the runs predate
                continue
            finite = vals[np.isfinite(vals)]
            ci = "n/a" if len(finite) < 2 else "[{:+.3g}, {:+.3g}]".format(*bootstrap_ci(finite))
            lines.append(f"| `{k}` | {finite.mean():+.4g} | {ci} | " + ", ".join(f"{x:.3g}" for x in vals) + " |")
    times = [t for t in (per_seed[s].get("train_time_s") for s in seeds) if t is not None]
    if times:
        lines += ["", f"LPT training wall time per seed: {min(times):.0f}-{max(times):.0f} s"]
    return "\n".join(lines)


def paired(per_seed: dict, method: str) -> str:
    """``method`` minus every other method, seed by seed (same seed, same data): mean and the 95 %
    bootstrap interval of the mean difference, and the per-seed differences."""
    seeds = sorted(per_seed, key=int)
    methods = methods_of(per_seed)
    if method not in methods:
        raise ValueError(f"--paired {method!r}: not a method of every seed; methods: {methods}")
    base = np.array([per_seed[s][method]["score"] for s in seeds])
    lines = [f"{method} minus each method, paired by seed ({len(seeds)} seeds)", "",
             "| minus | mean difference | 95 % CI (bootstrap over seeds) | per seed |", "| --- | --- | --- | --- |"]
    for m in methods:
        if m == method:
            continue
        d = base - np.array([per_seed[s][m]["score"] for s in seeds])
        lo, hi = bootstrap_ci(d)
        lines.append(f"| {m} | {d.mean():+.2f} | [{lo:+.2f}, {hi:+.2f}] | " + ", ".join(f"{x:+.1f}" for x in d) + " |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", default=None, help="write the table (Markdown) here")
    p.add_argument("--plot", default=None, help="draw the scores (PNG) here")
    p.add_argument("--paired", action="append", default=[], metavar="METHOD",
                   help="also print METHOD minus every other method, paired by seed (repeatable)")
    args = p.parse_args(argv)
    try:
        per_seed, meta = load(args.runs)
        text = "\n\n".join([table(per_seed, meta)] + [paired(per_seed, m) for m in args.paired])
    except (ValueError, FileNotFoundError) as e:  # a run that is not one, a method it lacks: say which
        p.error(str(e))
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.plot:
        plot(per_seed, meta, args.plot)


if __name__ == "__main__":
    main()
