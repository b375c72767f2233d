"""Does the behaviour follow the target? One ``(y, w)`` row of several seeds' target sweeps against another.

    python experiments/sweep_contrast.py runs/sweep_s*.json --high data_max:1 --low 0:1 [--out contrast.md]
    python experiments/sweep_contrast.py runs/sweep_s*.json --minus runs/dt_sweep_s*.json   # LPT's effect - DT's

Reads the ``--out`` JSON of ``experiments/target_sweep.py`` for each seed (one model a file) and,
for two rows ``TARGET:W`` of each, the score and success rate planned for ``--high`` minus the
same for ``--low``. Both rows of a sweep play the same episode starts (``evaluate(seed=0)``), so
the difference is paired by episode within a seed and by seed across files; the interval is the
95 % bootstrap over seeds of the per-seed differences (the same ``bootstrap_ci`` as the score
tables). Within each seed it also counts the episodes that succeed under one plan only.

Sweeps of the DT baseline (``target_sweep.py --policy dt``) have no weight: their rows are found
by ``TARGET`` alone, and all files must come from the same policy. ``--minus OTHER...`` contrasts
a second group of sweeps the same way (e.g. the same seeds' DT baselines, on the same starts) and
reports the difference of the two effects, paired by seed in the order the files are given: does
the behaviour of one method follow ``y`` more than the other's?
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from torchrl_lpt.eval import bootstrap_ci


def parse_row(spec: str) -> tuple[str, float]:
    """``"data_max:3"`` -> ``("data_max", 3.0)``; the weight defaults to 1."""
    target, _, w = spec.partition(":")
    if not target:
        raise ValueError(f"a row is TARGET[:W], got {spec!r}")
    try:
        return target, float(w) if w else 1.0
    except ValueError:
        raise ValueError(f"the weight of {spec!r} is not a number") from None


def find_row(sweep: dict, target: str, w: float, path) -> dict:
    """The row planned for ``target`` with weight ``w`` (a DT sweep's rows have ``w`` None: any ``w`` matches)."""
    rows = [r for r in sweep["rows"] if r["target"] == target and (r["w"] is None or r["w"] == w)]
    if not rows:
        have = ", ".join(r["target"] if r["w"] is None else f"{r['target']}:{r['w']:g}" for r in sweep["rows"])
        raise ValueError(f"{path} has no row {target}:{w:g} (it has {have})")
    return rows[0]


def contrast(paths, high: tuple[str, float], low: tuple[str, float]) -> dict:
    """Per seed and over seeds: score and success rate of the ``high`` row minus the ``low`` row."""
    if not paths:
        raise ValueError("give at least one sweep JSON")
    per_file, policies = [], set()
    for path in paths:
        sweep = json.loads(Path(path).read_text())
        policies.add(sweep.get("policy", "lpt"))
        if len(policies) > 1:
            raise ValueError(f"the sweeps mix policies {sorted(policies)} ({path}); contrast one policy at a time")
        hi, lo = find_row(sweep, *high, path), find_row(sweep, *low, path)
        if len(hi["returns"]) != len(lo["returns"]):
            raise ValueError(f"{path}: the two rows played {len(hi['returns'])} and {len(lo['returns'])} episodes")
        row = {"file": str(path), "y_high": hi["y"], "y_low": lo["y"], "episodes": len(hi["returns"]),
               "score_high": hi["score"], "score_low": lo["score"], "d_score": hi["score"] - lo["score"],
               "pred_high": hi["plan_return_pred"], "pred_low": lo["plan_return_pred"]}
        if hi.get("successes") is not None and lo.get("successes") is not None:
            sh, sl = np.asarray(hi["successes"], bool), np.asarray(lo["successes"], bool)
            row.update(success_high=float(sh.mean()), success_low=float(sl.mean()),
                       d_success=float(sh.mean() - sl.mean()),
                       only_high=int((sh & ~sl).sum()), only_low=int((sl & ~sh).sum()))
        per_file.append(row)
    out = {"policy": policies.pop(), "high": high, "low": low, "per_seed": per_file}
    for key in ("d_score", "d_success"):
        vals = [r[key] for r in per_file if key in r]
        if len(vals) == len(per_file):
            out[key] = summarise(vals)
    return out


def summarise(vals) -> dict:
    """Per-seed differences -> their mean, 95 % bootstrap interval and how many seeds are positive."""
    return {"per_seed": [float(v) for v in vals], "mean": float(np.mean(vals)), "ci95": bootstrap_ci(vals),
            "positive_seeds": int(sum(v > 0 for v in vals)), "n_seeds": len(vals)}


SUMMARIES = (("d_score", "score", "{:+.2f}"), ("d_success", "success rate", "{:+.1%}"))


def summary_line(label: str, d: dict, fmt: str, per_seed: bool = False) -> str:
    lo, hi = d["ci95"]
    per = f"; per seed {', '.join(fmt.format(v) for v in d['per_seed'])}" if per_seed else ""
    return (f"- {label}: {fmt.format(d['mean'])} [{fmt.format(lo)}, {fmt.format(hi)}] (95 % bootstrap over "
            f"{d['n_seeds']} seeds{per}), positive in {d['positive_seeds']} of {d['n_seeds']}")


def difference(a: dict, b: dict) -> dict:
    """Seed by seed (files in order), ``a``'s effect minus ``b``'s, for the score and the success rate."""
    if len(a["per_seed"]) != len(b["per_seed"]):
        raise ValueError(f"--minus needs as many sweeps as the first group: {len(a['per_seed'])} against "
                         f"{len(b['per_seed'])}")
    out = {"pairs": [(x["file"], y["file"]) for x, y in zip(a["per_seed"], b["per_seed"])]}
    for x, y in zip(a["per_seed"], b["per_seed"]):
        if x["episodes"] != y["episodes"]:
            raise ValueError(f"{x['file']} played {x['episodes']} episodes a row, {y['file']} {y['episodes']}: "
                             "pair sweeps of the same starts")
    for key in ("d_score", "d_success"):
        if key in a and key in b:
            out[key] = summarise([x[key] - y[key] for x, y in zip(a["per_seed"], b["per_seed"])])
    return out


def difference_markdown(diff: dict, a: dict, b: dict) -> str:
    name = {"lpt": "LPT", "dt": "DT"}
    lines = [f"\nEffect of the first group ({name.get(a['policy'], a['policy'])}) minus the second's "
             f"({name.get(b['policy'], b['policy'])}), paired by seed:", ""]
    lines += [summary_line(label, diff[key], fmt, per_seed=True) for key, label, fmt in SUMMARIES if key in diff]
    return "\n".join(lines) + "\n"


def to_markdown(res: dict) -> str:
    (th, wh), (tl, wl) = res["high"], res["low"]
    if res.get("policy") == "dt":
        head = f"DT baseline, token `{th}` minus `{tl}`"
    else:
        head = f"`{th}` (w = {wh:g}) minus `{tl}` (w = {wl:g})"
    lines = [f"{head}, same episode starts within a seed",
             "", "| file | y high / low | r(U(z)) high / low | score high / low | success high / low | "
             "episodes won by one plan only (high / low) |", "| --- | --- | --- | --- | --- | --- |"]
    for r in res["per_seed"]:
        succ = (f"{r['success_high']:.0%} / {r['success_low']:.0%}" if "d_success" in r else "-")
        only = f"{r['only_high']} / {r['only_low']} of {r['episodes']}" if "only_high" in r else "-"
        pred = "-" if r["pred_high"] is None else f"{r['pred_high']:.3g} / {r['pred_low']:.3g}"
        lines.append(f"| {Path(r['file']).name} | {r['y_high']:.3g} / {r['y_low']:.3g} | {pred} | "
                     f"{r['score_high']:.1f} / {r['score_low']:.1f} | {succ} | {only} |")
    lines.append("")
    lines += [summary_line(f"{label} difference", res[key], fmt) for key, label, fmt in SUMMARIES if key in res]
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sweeps", nargs="+", help="target_sweep.py --out JSON files, one a seed")
    p.add_argument("--high", default="data_max:1", help="TARGET[:W] (default data_max:1)")
    p.add_argument("--low", default="0:1", help="TARGET[:W] (default 0:1)")
    p.add_argument("--out", default=None, help="also write the table here (markdown)")
    p.add_argument("--plot", default=None, help="draw each seed's score and success under both rows (PNG)")
    p.add_argument("--minus", nargs="+", default=None, metavar="SWEEP",
                   help="a second group of sweeps (one a seed, same order): report the first group's effect minus its")
    args = p.parse_args(argv)
    missing = [s for s in args.sweeps + (args.minus or []) if not Path(s).is_file()]
    if missing:
        p.error(f"no such sweep file: {', '.join(missing)}")
    if args.plot:
        from torchrl_lpt.plots import require_plots

        require_plots()  # the [plots] extra's error now, before the files are read
    try:
        res = contrast(args.sweeps, parse_row(args.high), parse_row(args.low))
        other = contrast(args.minus, parse_row(args.high), parse_row(args.low)) if args.minus else None
        diff = difference(res, other) if other else None
    except ValueError as e:
        p.error(str(e))
    text = to_markdown(res)
    if other:
        text += "\n" + to_markdown(other) + difference_markdown(diff, res, other)
        res = res | {"minus": other, "difference": diff}
    print(text, end="")
    if args.out:
        Path(args.out).write_text(text)
    if args.plot:
        plot(res, args.plot)
    return res


def plot(res: dict, path) -> None:
    from torchrl_lpt.plots import paired_seeds

    (th, wh), (tl, wl) = res["high"], res["low"]
    rows = res["per_seed"]
    dt = res.get("policy") == "dt"
    panels = {"normalised score": ([r["score_low"] for r in rows], [r["score_high"] for r in rows])}
    if "d_success" in res:
        panels["success rate"] = ([r["success_low"] for r in rows], [r["success_high"] for r in rows])
    labels = tuple(f"y={rows[0][k]:.3g}" + ("" if dt else f", w={w:g}") for k, w in (("y_low", wl), ("y_high", wh)))
    what = "DT's token at" if dt else "planned for"
    paired_seeds(panels, labels, path,
                 title=f"{what} {th} vs {tl}: one line a seed, {rows[0]['episodes']} episodes each, same starts")


if __name__ == "__main__":
    main()
