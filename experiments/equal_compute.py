"""Equal compute: LPT against DT-final, DT-RTG, BC, CQL and IQL given the same training CPU time, with learning curves.

A DT step costs about a tenth of an LPT step, so a comparison at equal gradient steps gives DT a tenth of
LPT's compute. Here every method gets the same training budget, measured as CPU seconds of its own
training in the same process (one torch thread; evaluation excluded). Load on the cores inflates CPU time
less than wall-clock time, but it does inflate it: on this project's 2-core machine one LPT step took 1.04
CPU s alone and 1.8 CPU s beside four other jobs (load 7), and the methods train one after the other, so a
load that changes during a seed shifts the budgets. Run it alone on the machine; it warns when it starts on
a loaded one. Per seed:

1. LPT trains ``--steps`` steps with the example's config (preset, profile, ``key=value`` overrides:
   ``examples/lpt_d4rl.py`` builds it); it is evaluated at ``--points`` evenly spaced steps (LPT-EI, and
   LPT at the end), each point recording the training CPU seconds so far. LPT's last point sets the budget.
   Then, outside every clock (``--no-diagnose`` skips it): LPT's checkpoint
   (``OUT/seed{N}/checkpoint.pt``), its plan diagnostics on the held-out trajectories
   (``OUT/seed{N}/diagnostics.json``, ``torchrl_lpt.diagnostics``) and *plan steers*: LPT's last point
   replayed on the same episode starts with plans for y = 0 (rows of method ``LPT y=0``).
2. Each baseline (``--baseline``, as the example's) trains until its own training CPU time reaches
   ``--extend`` times that budget (default 1: equal compute), evaluated at the same CPU-time fractions of
   it; ``dt.``/``bc.``/``cql.``/``iql.`` overrides as the example's (their ``train_steps`` gives way to
   the steps that fit in the budget, measured by a 25-step probe, and ``--max-steps``). DT-RTG, CQL and
   IQL learn from the dense rewards, the delayed ones or both (``--rewards``, as the example's).
3. ``OUT/seed{N}/curves.json`` holds the rows ``{method, point, step, cpu_s, score, success}``; a seed
   whose file has every asked method is skipped (run it again to continue), so a stopped job loses one
   seed at most. A seed whose file lacks an asked baseline gets that baseline only, trained to the
   budget its LPT rows recorded (LPT is not trained again): a later job adds baselines to a finished
   study. Every job in one ``OUT`` must run the same study (dataset, budget, points, evaluation,
   overrides: ``OUT/run.json``); one with other settings is refused before any work.

Then ``OUT/summary.md`` (the score at equal compute, mean and 95 % bootstrap interval, paired LPT-EI minus
each baseline, seed by seed; the plan's information gain and plan steers) and ``OUT/curves.png`` (score against training CPU seconds, mean over seeds).

    python -m torchrl_lpt.data generate maze2d-umaze-stitch --steps 100000
    python experiments/equal_compute.py --dataset torchrl_lpt/maze2d-umaze-stitch-v0 --steps 1000 \\
        --seeds 0 1 2 3 4 --out runs/equal_stitch --baseline dt -- return_sigma=0.1 n_layers=2
    python experiments/equal_compute.py --summarize runs/equal_stitch      # the table and figure only
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

METHODS = {"dt": "DT-final", "dt-rtg": "DT-RTG", "bc": "BC", "cql": "CQL", "iql": "IQL"}
STEER = "LPT y=0"  # LPT's last point replayed with plans for y = 0 (plan steers); not a method of the table


def parse_args(argv=None):
    p = argparse.ArgumentParser(description="LPT against the baselines at equal training CPU time, with learning "
                                            "curves (see the module docstring)")
    p.add_argument("--dataset", default="maze2d-umaze", help="as examples/lpt_d4rl.py --dataset")
    p.add_argument("--dataset-steps", type=int, default=30_000, help="size of a generated dataset (transitions)")
    p.add_argument("--steps", type=int, default=1000, help="LPT's gradient steps (its budget)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--points", type=int, default=4, help="evaluations per method along its curve (>= 1)")
    p.add_argument("--extend", type=float, default=1.0, help="baselines train to this many times LPT's CPU "
                   "time (> 1 shows where they plateau; the table is read at 1)")
    p.add_argument("--max-steps", type=int, default=1_000_000, help="a baseline's step cap")
    p.add_argument("--baseline", action="append", choices=sorted(METHODS), default=[])
    p.add_argument("--rewards", choices=("dense", "delayed", "both"), default="dense",
                   help="as examples/lpt_d4rl.py --rewards: the step rewards of dt-rtg, cql and iql (both: two rows "
                        "each, 'NAME (delayed)' the second)")
    p.add_argument("--target-return", default="data_max")
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--n-envs", type=int, default=10)
    p.add_argument("--out", default="runs/equal_compute")
    p.add_argument("--no-diagnose", dest="diagnose", action="store_false",
                   help="skip what follows LPT's last point outside every clock: its checkpoint "
                        "(OUT/seed{N}/checkpoint.pt), the plan diagnostics on the held-out trajectories and "
                        "'plan steers' (LPT on the same episode starts planned for y = 0)")
    p.add_argument("--summarize", metavar="OUT", default=None, help="only write OUT's table and figure")
    p.add_argument("overrides", nargs="*", help="key=value (LPTConfig), dt.key=value, bc.key=value, cql.key=value, "
                                                "iql.key=value")
    args = p.parse_args(argv)
    for flag, low in (("steps", 1), ("points", 1), ("eval_episodes", 1), ("n_envs", 1), ("max_steps", 1)):
        if getattr(args, flag) < low:
            p.error(f"--{flag.replace('_', '-')} must be >= {low}, got {getattr(args, flag)}")
    if not args.extend >= 1:
        p.error(f"--extend must be >= 1 (1: equal compute), got {args.extend}")
    return args


class CpuClock:
    """Training CPU seconds of this process: ``with clock.paused():`` leaves evaluation out."""

    def __init__(self):
        self.t0, self.off = time.process_time(), 0.0

    def __call__(self) -> float:
        return time.process_time() - self.t0 - self.off

    def pause(self):
        return time.process_time()

    def resume(self, since):
        self.off += time.process_time() - since


def run_seed(seed: int, args, ex, dataset, dataset_id, cfg, baseline_cfgs, target, make_env, heldout=None,
             seed_dir: Path | None = None, done_rows: list[dict] | None = None) -> tuple[list[dict], dict | None]:
    """The rows of one seed and, with ``args.diagnose``, LPT's plan diagnostics (``PlanDiagnostics.to_dict``).

    ``done_rows``: the rows of a seed run before (its ``curves.json``). They are kept, LPT is not trained
    again, and only the asked baselines they lack are trained, to the budget their LPT rows recorded
    (diagnostics ``None``)."""
    import torch

    from torchrl_lpt.diagnostics import diagnose_run
    from torchrl_lpt.eval import evaluate
    from torchrl_lpt.factory import make_actor
    from torchrl_lpt.planning import PlanStart
    from torchrl_lpt.train import TrainingRun

    # the example's evaluation: a SerialEnv of --n-envs (its default; ParallelEnv workers would compete for the cores)
    eval_kw = dict(episodes=args.eval_episodes, n_envs=args.n_envs, ref_scores=dataset.ref_scores,
                   max_steps=cfg.max_episode_steps or 1000, seed=seed, parallel=False)
    rows = list(done_rows or [])

    def record(method, point, step, cpu, res):
        rows.append({"method": method, "point": point, "step": step, "cpu_s": cpu, "score": float(res.score),
                     "success": None if res.success is None else float(res.success.mean())})
        print(f"seed {seed} {method} point {point}: step {step}, {cpu:.0f} CPU s, score {res.score:.1f}", flush=True)

    if done_rows is not None:
        return _train_baselines(seed, args, ex, dataset, baseline_cfgs, target, make_env, eval_kw, rows, record,
                                lpt_budget(rows, args.points)), None
    # 1. LPT, Algorithm 1 as the example runs it; evaluated at evenly spaced steps
    at = {round(args.steps * (i + 1) / args.points): i + 1 for i in range(args.points)}
    ckpt = seed_dir / "checkpoint.pt" if args.diagnose and seed_dir is not None else None
    run = TrainingRun(dataset, cfg, steps=args.steps, seed=seed, progress=True, checkpoint=ckpt)
    clock = CpuClock()
    for step in run:
        sample = run.replay_buffer.sample()
        out = run.posterior(sample)
        run.mle_step(out, sample)
        run.write_back_chains(sample, out)
        if step + 1 in at:
            cpu, since = clock(), clock.pause()
            start = PlanStart.from_config(cfg, run.chains(), dataset.returns, loss=run.loss, dataset=dataset,
                                          targets=[target])
            # LPT-EI along the curve where its weight acts (LPTConfig.guidance_acts), else LPT; LPT too at the end
            curve = ("LPT-EI", cfg.guidance_weight_ei) if cfg.guidance_acts else ("LPT", cfg.guidance_weight)
            labels = [curve] + ([("LPT", cfg.guidance_weight)] if at[step + 1] == args.points and cfg.guidance_acts
                                else [])
            for label, w in labels:
                actor = make_actor(run.loss, cfg, target_return=target, guidance_weight=w, plan_start=start)
                record(label, at[step + 1], step + 1, cpu, evaluate(actor, make_env, **eval_kw))
            run.loss.train()
            clock.resume(since)
    budget = rows[-1]["cpu_s"]
    diagnostics = None
    if args.diagnose:  # outside every clock: LPT's training is over, the baselines' has not begun
        run.save(args.steps)
        run.loss.eval()
        # plan steers: the same episode starts (the evaluation's seed) planned for y = 0, LPT's weight
        actor = make_actor(run.loss, cfg, target_return=0.0, guidance_weight=cfg.guidance_weight, plan_start=start)
        record(STEER, args.points, args.steps, budget, evaluate(actor, make_env, **eval_kw))
        print(f"seed {seed}: plan diagnostics (a minute or more on a CPU) ...", flush=True)
        found = diagnose_run(run.loss, cfg, dataset, target_return=target, plan_start=start, heldout=heldout,
                             seed=seed, guidance_weights=(cfg.guidance_weight,))
        diagnostics = found[0].to_dict()
        print(f"seed {seed}: plan information gain {diagnostics['info_gain']:+.4f} nats/step", flush=True)

    return _train_baselines(seed, args, ex, dataset, baseline_cfgs, target, make_env, eval_kw, rows, record,
                            budget), diagnostics


def lpt_budget(rows: list[dict], points: int) -> float:
    """The training CPU seconds of LPT's last point in a seed's rows (the budget every baseline gets)."""
    cpu = [r["cpu_s"] for r in rows if r["method"] in ("LPT", "LPT-EI") and r["point"] == points]
    if not cpu:
        raise SystemExit(f"these rows have no LPT row at point {points} (the budget): {sorted({r['method'] for r in rows})}")
    return max(cpu)


def _train_baselines(seed, args, ex, dataset, baseline_cfgs, target, make_env, eval_kw, rows, record,
                     budget: float) -> list[dict]:
    """2. Each asked baseline the rows lack, until its own training CPU time reaches the budget (times --extend)."""
    from torchrl_lpt.eval import evaluate

    have = {r["method"] for r in rows}
    marks = [budget * (i + 1) / args.points for i in range(int(np.ceil(args.points * args.extend)))]
    for name, bcfg, label, data in ex.baseline_runs(baseline_cfgs, dataset, args.rewards):
        if label in have:  # trained by an earlier job of this seed
            continue
        module = ex.BASELINES[name][1]
        train_fn = getattr(__import__(f"torchrl_lpt.baselines.{module}", fromlist=["_"]), f"train_{module}")
        todo, clock = list(marks), None

        def callback(done, result, todo=todo, label=label, module=module):
            nonlocal clock
            if clock is None:  # from the end of the first step, as LPT's clock starts after its set-up
                clock = CpuClock()
            if clock() < todo[0]:
                return False
            cpu, since = clock(), clock.pause()
            policy = result.policy(target) if module == "dt" else result.policy()
            record(label, len(marks) - len(todo) + 1, done, cpu, evaluate(policy, make_env, **eval_kw))
            todo.pop(0)
            clock.resume(since)
            return not todo

        # the step cap is about what fits in the budget (steps 5-25 of a probe give the CPU cost per step),
        # 1.5x: DT's warm-up is a fraction of its steps, so an oversized cap would leave it warming up
        ticks = {}
        train_fn(data, bcfg, steps=25, seed=seed, progress=False,
                 callback=lambda done, _: ticks.setdefault(done, time.process_time()) and False)
        per_step = (ticks[25] - ticks[5]) / 20
        cap = min(args.max_steps, int(1.5 * budget * args.extend / per_step) + 100)
        clock = None
        result = train_fn(data, bcfg, steps=cap, seed=seed, progress=True, callback=callback)
        if todo:  # the cap came first (the probe's cost per step was high): the last weights, at the CPU they had
            cpu = clock()
            print(f"seed {seed} {label}: the step cap ({cap}) came at {cpu:.0f} CPU s, before the point at "
                  f"{todo[0]:.0f}; recording the final weights as that point", flush=True)
            policy = result.policy(target) if module == "dt" else result.policy()
            record(label, len(marks) - len(todo) + 1, cap, cpu, evaluate(policy, make_env, **eval_kw))
    return rows


def _write_atomic(path: Path, obj) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


def bootstrap(x, n=10_000, seed=0):
    x = np.asarray(x, float)
    if len(x) < 2:
        return float("nan"), float("nan")
    means = np.random.default_rng(seed).choice(x, (n, len(x))).mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _interval(x, fmt=".1f") -> str:
    """The 95 % bootstrap interval of the mean, or "(one seed: no interval)"."""
    lo, hi = bootstrap(x)
    return "(one seed: no interval)" if lo != lo else f"[{lo:{fmt}}, {hi:{fmt}}]"


def summarize(out: Path) -> str:
    per_seed = {int(f.parent.name[4:]): json.loads(f.read_text()) for f in sorted(out.glob("seed*/curves.json"))}
    if not per_seed:
        raise SystemExit(f"{out}: no seed*/curves.json yet")
    info = json.loads((out / "run.json").read_text())
    n_points = info["points"]
    at_budget = {}  # method -> seed -> the row at the budget (point n_points)
    for seed, rows in per_seed.items():
        for r in rows:
            if r["point"] == n_points:
                at_budget.setdefault(r["method"], {})[seed] = r
    seeds = sorted(per_seed)
    lines = [f"# Equal compute: {info['dataset']}, seeds {', '.join(map(str, seeds))}", "",
             f"Every method trained for LPT's training CPU time ({info['steps']} LPT steps; one torch thread, "
             f"evaluation excluded); {info['eval_episodes']} episodes per evaluation, target y = {info['target']:g}.",
             *[f"Command: `{c}`" for c in info.get("commands", [info.get("command")])], "",
             "| method | score [95 % CI] | success | steps at the budget | training CPU s |",
             "| --- | --- | --- | --- | --- |"]
    steer = at_budget.pop(STEER, {})
    for method, by_seed in at_budget.items():
        s = [by_seed[k]["score"] for k in seeds if k in by_seed]
        succ = [by_seed[k]["success"] for k in seeds if k in by_seed and by_seed[k]["success"] is not None]
        steps = [by_seed[k]["step"] for k in seeds if k in by_seed]
        cpu = [by_seed[k]["cpu_s"] for k in seeds if k in by_seed]
        lines.append(f"| {method} | {np.mean(s):.1f} {_interval(s)} | "
                     + (f"{np.mean(succ):.0%}" if succ else "–")
                     + f" | {min(steps)}–{max(steps)} | {min(cpu):.0f}–{max(cpu):.0f} |")
    lpt = "LPT-EI" if "LPT-EI" in at_budget else "LPT"  # LPT-EI where its weight acts (the run's planner)
    if lpt in at_budget:
        lines += ["", "| paired, seed by seed | difference [95 % CI] | seeds > 0 |", "| --- | --- | --- |"]
        for method, by_seed in at_budget.items():
            if method.startswith("LPT"):
                continue
            common = [k for k in seeds if k in by_seed and k in at_budget[lpt]]
            d = [at_budget[lpt][k]["score"] - by_seed[k]["score"] for k in common]
            lines.append(f"| {lpt} − {method} | {np.mean(d):+.1f} {_interval(d, '+.1f')} | "
                         f"{sum(x > 0 for x in d)} of {len(d)} |")
    lines += _plan_lines(out, seeds, at_budget.get("LPT", {}), steer)
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    contiguous = seeds == list(range(seeds[0], seeds[-1] + 1))
    which = (f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}-{seeds[-1]}" if contiguous
             else "seeds " + ", ".join(map(str, seeds)))
    _plot(per_seed, out / "curves.png", f"{info['dataset']}: score against training CPU time ({which})")
    return text


def _plan_lines(out: Path, seeds, lpt: dict, steer: dict) -> list[str]:
    """Plan used (the held-out information gain) and plan steers (LPT at y minus LPT at y = 0 on the same
    episode starts, seed by seed), for the seeds that have them."""
    lines = []
    gains = {k: json.loads(f.read_text())["info_gain"] for k in seeds
             if (f := out / f"seed{k}" / "diagnostics.json").is_file()}
    if gains:
        g = list(gains.values())
        lines += ["", f"Plan used: information gain {np.mean(g):+.3f} {_interval(g, '+.3f')} nats/step on the "
                  f"held-out trajectories ({len(g)} seeds; > 0.01: the generator uses its plan)."]
    common = [k for k in seeds if k in steer and k in lpt]
    if common:
        succ = [100 * (lpt[k]["success"] - steer[k]["success"]) for k in common
                if lpt[k]["success"] is not None and steer[k]["success"] is not None]
        score = [lpt[k]["score"] - steer[k]["score"] for k in common]
        lines += ["", "Plan steers (LPT planned for the target minus LPT planned for y = 0, same episode starts, "
                  "seed by seed): score " f"{np.mean(score):+.1f} {_interval(score, '+.1f')}"
                  + (f", success {np.mean(succ):+.1f} points {_interval(succ, '+.1f')}" if succ else "")
                  + f" ({sum(x > 0 for x in score)} of {len(score)} seeds above 0 in score)."]
    return lines


def _plot(per_seed: dict, path: Path, title: str) -> None:
    from torchrl_lpt.plots import _pyplot, _save

    plt = _pyplot()
    curves = {}
    for rows in per_seed.values():
        for r in rows:
            if r["method"] == STEER:
                continue
            curves.setdefault(r["method"], {}).setdefault(r["point"], []).append((r["cpu_s"], r["score"]))
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for method, points in curves.items():
        pts = [np.mean(v, 0) for _, v in sorted(points.items())]
        err = [np.std([s for _, s in v]) / max(1, np.sqrt(len(v))) for _, v in sorted(points.items())]
        x, y = np.array([p[0] for p in pts]), np.array([p[1] for p in pts])
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=method)
    budget = np.mean([max(r["cpu_s"] for r in rows if r["method"].startswith("LPT")) for rows in per_seed.values()])
    ax.axvline(budget, color="grey", ls=":", label="LPT's budget")
    ax.set_xlabel("training CPU seconds (one thread)")
    ax.set_ylabel("normalised score (mean ± s.e. over seeds)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    _save(fig, path)


# what makes two jobs in one OUT the same study (their seeds compare; --seeds, --baseline and --extend may differ)
STUDY_KEYS = ("dataset", "dataset_steps", "steps", "points", "eval_episodes", "n_envs", "target_return", "overrides")


def check_same_study(out: Path, args) -> dict:
    """``OUT/run.json`` of an earlier job (``{}`` if none); exits naming the settings that differ from this
    job's, before any work: rows of other settings would be averaged together."""
    f = out / "run.json"
    if not f.is_file():
        return {}
    previous = json.loads(f.read_text())
    study = previous.get("study", {})  # runs before 2026-12-25 did not record it
    differ = [f"--{k.replace('_', '-')} {study[k]!r} there, {getattr(args, k)!r} here"
              for k in STUDY_KEYS if k in study and study[k] != getattr(args, k)]
    if differ:
        raise SystemExit(f"{out} holds a study with other settings ({'; '.join(differ)}): its seeds would not "
                         "compare with this job's; give this one another --out")
    return previous


def warn_if_loaded(limit: float = 1.0) -> float:
    """Warn (stderr) when the machine is already busy: CPU seconds per step rise under contention (module
    docstring), so equal CPU budgets are only equal compute on an otherwise idle machine. Returns the load."""
    import os

    load = os.getloadavg()[0]
    if load > limit:
        print(f"warning: load average {load:.1f} before this job started: CPU time per step rises under "
              "contention (1.04 -> 1.8 CPU s per LPT step at load 7 on 2 cores), which shifts the equal-compute "
              "budgets; run this study alone on the machine", file=sys.stderr, flush=True)
    return load


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.summarize:
        print(summarize(Path(args.summarize)))
        return
    warn_if_loaded()
    import torch

    import lpt_d4rl as ex
    from torchrl_lpt.factory import dataset_spec, return_scale
    from torchrl_lpt.langevin import check_plan_target
    from torchrl_lpt.planning import resolve_target

    ex_argv = ["--dataset", args.dataset, "--dataset-steps", str(args.dataset_steps), "--steps", str(args.steps),
               "--no-plots", *sum((["--baseline", b] for b in args.baseline), []), "--rewards", args.rewards,
               "--out", args.out, "--resume",  # its run-folder check: this study continues the seeds it has not done
               *args.overrides]
    ex_args = ex.parse_args(ex_argv)  # the example's checks and config, as its own run would make them
    ex.check_inputs(ex_args)
    out = Path(args.out)
    previous = check_same_study(out, args)
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    dataset, dataset_id = ex.load_dataset(ex_args)
    dataset, heldout = dataset.split(ex_args.heldout_fraction, seed=0)  # the example's training part
    env_spec = dataset.metadata.get("eval_env_spec") or dataset.metadata.get("env_spec")
    cfg, baseline_cfgs = ex.make_config(ex_args, dataset_id, env_spec)
    cfg = replace(cfg, train_steps=args.steps)  # TrainingRun's schedule runs over --steps, as the example's
    target = resolve_target(args.target_return, cfg, {"return_max": float(dataset.returns.max())}, dataset.ref_scores)
    check_plan_target(target, dataset.return_loc, return_scale(dataset_spec(dataset), cfg))
    make_env, _ = ex.env_factory(dataset, dataset_id, ex_args.root)
    command = " ".join(["python experiments/equal_compute.py", *(argv if argv is not None else sys.argv[1:])])
    commands = previous.get("commands", [previous["command"]] if "command" in previous else [])
    info = {"dataset": dataset_id, "steps": args.steps, "points": args.points, "eval_episodes": args.eval_episodes,
            "target": target, "config": cfg.to_dict(), "study": {k: getattr(args, k) for k in STUDY_KEYS},
            "commands": commands + [command] * (command not in commands)}
    _write_atomic(out / "run.json", info)
    labels = [label for _, _, label, _ in ex.baseline_runs(baseline_cfgs, None, args.rewards)]
    for seed in args.seeds:
        path = out / f"seed{seed}" / "curves.json"
        done_rows = json.loads(path.read_text()) if path.exists() else None
        if done_rows is not None:
            missing = [m for m in labels if m not in {r["method"] for r in done_rows}]
            if not missing:
                print(f"seed {seed}: done ({path}), skipped")
                continue
            print(f"seed {seed}: done ({path}) but without {', '.join(missing)}: training those to its LPT budget",
                  flush=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        rows, diagnostics = run_seed(seed, args, ex, dataset, dataset_id, cfg, baseline_cfgs, target, make_env,
                                     heldout=heldout, seed_dir=path.parent, done_rows=done_rows)
        if diagnostics is not None:
            _write_atomic(path.parent / "diagnostics.json", diagnostics)
        _write_atomic(path, rows)  # last: its presence marks the seed done
        torch.set_num_threads(1)  # a batched env's close raises it (TorchRL 0.15); evaluate restores it too
    print(summarize(out))


if __name__ == "__main__":
    main()
