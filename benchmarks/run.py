"""All LPT speed/memory benchmarks: ``python benchmarks/run.py [--quick] [--threads N]``.

Prints the tables, checks the targets of issue #6 (as ratios measured in this run) and writes
``benchmarks/results/latest.json`` and ``latest.md``. About 14 minutes on 2 quiet CPU cores
with one thread (``--quick``: about 6). Each measurement runs in a fresh process.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/run.py`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "benchmarks"

from benchmarks import bench_act, bench_compile, bench_kernels, bench_profile, bench_train  # noqa: E402
from benchmarks.common import HOPPER, HOPPER_SPLIT, TINY, Table, machine_info  # noqa: E402

SECTIONS = ("train", "scaling", "plan_act", "profile", "kernels")
# run when named in --only: torch.compile against eager (minutes of compiling); the memory options at batch 16
OPTIONAL = ("compile", "memory")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--threads", type=int, default=1, help="torch threads per measurement (default 1)")
    p.add_argument("--quick", action="store_true", help="fewer repeats, no batch-16 dense-explicit, shorter sweeps")
    p.add_argument("--only", default=",".join(SECTIONS),
                   help=f"comma-separated subset of {SECTIONS + OPTIONAL} (default: {SECTIONS})")
    p.add_argument("--no-malloc-tuning", action="store_true", help="leave glibc malloc at its defaults")
    p.add_argument("--no-dense-scaling", action="store_true",
                   help="skip the dense reference's sweep over T <= 2000 (always skipped with --quick)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"), help="output directory")
    p.add_argument("--smoke", action="store_true", help="tiny model, in-process: seconds (for the test suite)")
    a = p.parse_args(argv)
    only = set(a.only.split(","))
    unknown = only - set(SECTIONS + OPTIONAL)
    if unknown:
        p.error(f"unknown sections {sorted(unknown)}; choose from {SECTIONS + OPTIONAL}")
    tune = not a.no_malloc_tuning and not a.smoke
    kw = dict(threads=a.threads, quick=a.quick or a.smoke, tune_malloc=tune, isolated=not a.smoke)
    if a.smoke:
        configs, T, batches, lengths, episode, n_envs = (TINY,), 20, (2,), (10, 20, 40), 20, 2
        dense_lengths = () if a.no_dense_scaling else (10, 20)
    else:
        configs, T, batches, lengths, episode, n_envs = (HOPPER, HOPPER_SPLIT), 1000, (4, 16), \
            (250, 500, 1000, 2000) + (() if a.quick else (4000,)), 1000, 16
        dense_lengths = () if a.no_dense_scaling or a.quick else (250, 500, 1000, 2000)

    info_start = machine_info(a.threads)
    t0 = time.time()
    tables, raw = [], {}
    if "train" in only:
        t, raw["train"] = bench_train.table(configs=configs, batches=batches, T=T, **kw)
        tables.append(t)
        print(t.text(), flush=True)
    if "memory" in only:
        t, raw["memory"] = bench_train.memory_table(cfg=configs[0], batch=batches[-1], T=T,
                                                    chunk=max(1, batches[-1] // 4), **kw)
        tables.append(t)
        print(t.text(), flush=True)
    if "scaling" in only:
        t, raw["scaling"] = bench_train.scaling_table(cfg=configs[0], batch=batches[0], lengths=lengths,
                                                      dense_lengths=dense_lengths, **kw)
        tables.append(t)
        print(t.text(), flush=True)
    if "plan_act" in only:
        ts, raw["plan_act"] = bench_act.tables(configs=configs, n_envs=n_envs, episode=episode, **kw)
        tables += ts
        for t in ts:
            print(t.text(), flush=True)
    if "profile" in only:
        ts, raw["profile"] = bench_profile.tables(cfg=configs[0], batch=batches[0], T=T, n_envs=n_envs, **kw)
        tables += ts
        for t in ts:
            print(t.text(), flush=True)
    if "kernels" in only:
        cases = dict(train_cases=((TINY, T),), batch=batches[0], plan_configs=(TINY,), n_envs=n_envs) if a.smoke else {}
        ts, raw["kernels"] = bench_kernels.tables(**cases, **kw)
        tables += ts
        for t in ts:
            print(t.text(), flush=True)
    if "compile" in only:
        t, raw["compile"] = bench_compile.table(threads=a.threads, quick=a.quick or a.smoke)
        tables.append(t)
        print(t.text(), flush=True)
    info_end = machine_info(a.threads)
    targets = check_targets(raw, configs[0], T, batches[0], n_envs)
    print(targets.text())
    elapsed = time.time() - t0
    header = (f"{info_start['cpu']}, {info_start['logical_cpus']} logical CPUs, torch {info_start['torch']} "
              f"({info_start['cpu_capability']}), {a.threads} thread(s) per measurement; load average "
              f"{info_start['loadavg_1_5_15']} at start, {info_end['loadavg_1_5_15']} at end; "
              f"{info_start['date']}; {elapsed / 60:.1f} min; no GPU used.")
    print(header)
    result = {"machine": info_start, "machine_end": info_end, "elapsed_s": elapsed, "args": vars(a),
              "configs": [dataclasses.asdict(c) for c in configs], "raw": raw,
              "targets": targets.rows}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "smoke" if a.smoke else ("latest-quick" if a.quick else "latest")
    (out / f"{name}.json").write_text(json.dumps(result, indent=1, default=str))
    md = [f"# LPT benchmarks ({'quick' if a.quick else 'full'} run)", "", header, ""]
    md += [t.markdown() for t in tables + [targets]]
    (out / f"{name}.md").write_text("\n".join(md))
    print(f"wrote {out / name}.json and .md")
    return result


def check_targets(raw: dict, cfg, T: int, batch: int, n_envs: int) -> Table:
    t = Table("Targets (issue #6), ratios from this run", ["target", "measured", "met"])

    def find(rows, **kv):
        return next((r for r in rows if all(r.get(k) == v for k, v in kv.items())), None)

    train = raw.get("train", [])
    for label in dict.fromkeys(r["cfg"] for r in train if r["generator"] == "ours"):
        ours = find(train, generator="ours", batch=batch, cfg=label)
        for ref in ("dense-sdpa", "dense-explicit"):
            dense = find(train, generator=ref, batch=batch)
            if ours and dense:
                w, c = dense["wall_s"] / ours["wall_s"], dense["cpu_s"] / ours["cpu_s"]
                t.add(f"training >= 5x {ref} (T={T}, batch {batch}, {label})",
                      f"{w:.2f}x wall, {c:.2f}x CPU", "yes" if min(w, c) >= 5 else "no")
    bf = find(train, generator="ours-bf16", batch=batch)
    dense = find(train, generator="dense-sdpa", batch=batch)
    if bf and dense:
        w, c = dense["wall_s"] / bf["wall_s"], dense["cpu_s"] / bf["cpu_s"]
        t.add("  (opt-in bf16 autocast vs fp32 dense-sdpa)", f"{w:.2f}x wall, {c:.2f}x CPU",
              "yes" if min(w, c) >= 5 else "no")
    sc = {r["T"]: r for r in raw.get("scaling", []) if r["generator"] == "ours"}
    dense_sc = {r["T"]: r for r in raw.get("scaling", []) if r["generator"] == "dense-sdpa"}
    for T_ in sorted(set(sc) & set(dense_sc)):
        w, c = dense_sc[T_]["wall_s"] / sc[T_]["wall_s"], dense_sc[T_]["cpu_s"] / sc[T_]["cpu_s"]
        t.add(f"  (speed-up vs dense-sdpa at T={T_}, batch {batch}, scaling sweep)", f"{w:.2f}x wall, {c:.2f}x CPU", "-")
    if 1000 in sc and 4000 in sc:
        w, c = sc[4000]["wall_s"] / sc[1000]["wall_s"], sc[4000]["cpu_s"] / sc[1000]["cpu_s"]
        t.add(f"T=4000 costs <= 4.5x T=1000 ({cfg.label()})", f"{w:.2f}x wall, {c:.2f}x CPU",
              "yes" if max(w, c) <= 4.5 else "no")
    elif sc:
        Ts = sorted(sc)
        c = sc[Ts[-1]]["cpu_s"] / sc[Ts[0]]["cpu_s"]
        t.add(f"linear scaling, T={Ts[-1]} vs T={Ts[0]} (CPU)", f"{c:.2f}x for {Ts[-1] / Ts[0]:.0f}x steps", "-")
    for entry in raw.get("plan_act", []):
        if entry.get("task") == "act":
            w = entry["full_history"]["episode_mean_step_s"] / entry["cached"]["per_env_step_s"]
            c = entry["full_history"]["episode_mean_step_cpu_s"] / entry["cached"]["per_env_step_cpu_s"]
            t.add(f"acting {n_envs} envs >= 100x full-history batch 1 ({entry['cfg']})", f"{w:.0f}x wall, {c:.0f}x CPU",
                  "yes" if min(w, c) >= 100 else "no")
        if entry.get("task") == "plan":
            s, c = entry[str(n_envs)]["wall_s"], entry[str(n_envs)]["cpu_s"]
            t.add(f"z inference for {n_envs} envs <= 0.1 s", f"{s:.2f} s wall, {c:.2f} s CPU",
                  "yes" if max(s, c) <= 0.1 else "no")
    return t


if __name__ == "__main__":
    main()
