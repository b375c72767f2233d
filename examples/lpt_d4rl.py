"""Latent Plan Transformer, end to end: data -> train -> plan -> evaluate -> table + plots.

    python examples/lpt_d4rl.py                                   # small maze2d-umaze run (CPU profile)
    python examples/lpt_d4rl.py --dataset maze2d-medium --dataset-steps 200000 --seeds 0 1 2 --baseline dt
    python examples/lpt_d4rl.py --dataset mujoco/hopper/medium-v0 --profile paper train_steps=50000
    python examples/lpt_d4rl.py --out runs/x --resume             # continue from runs/x/seed*/checkpoint.pt
    python examples/lpt_d4rl.py --out runs/x --force              # delete the run in runs/x and start afresh
    torchrun --standalone --nproc_per_node 2 examples/lpt_d4rl.py # data-parallel (docs/scaling.md)

Configuration: flags for the run (below), then ``key=value`` overrides of the
preset's :class:`~torchrl_lpt.config.LPTConfig` fields (``hidden=64 lr=3e-4``),
and ``dt.key=value`` / ``bc.`` / ``cql.`` / ``iql.`` for the baselines' configs (``--baseline``).
``--profile small`` (default) shrinks the preset so that it trains on a CPU
(:data:`SMALL`) and gives the generator at least :data:`SMALL_DT`'s depth (two layers;
``n_layers=1`` keeps maze2d-umaze's one); ``--profile paper`` keeps the appendix-table sizes.

Steps, top to bottom: (1) parse the run config, (2) get the data (generate a
maze on first use, or read a local Minari dataset), (3) pick the preset and the
planning target, (4) per seed: Algorithm 1's loop (Langevin posterior, MLE step, chain write-back;
:class:`~torchrl_lpt.train.TrainingRun` does resume, Ctrl-C, logging, evaluation and checkpoints
around it), then evaluate LPT (w=1), LPT-EI (w=guidance_weight_ei) and optionally DT, (5)
write the score table (Markdown + JSON) and the figures.

Under ``torchrun`` every rank trains its shard of the trajectories (``TrainingRun`` is
data-parallel, :mod:`torchrl_lpt.distributed`); rank 0 alone prepares the run folder and the
data (the others wait, then read it), evaluates, writes the table and the figures.

Every argument is checked before any work (dataset, preset, overrides, target); a
run folder that holds a run is continued (``--resume``) or replaced (``--force``),
never mixed; Ctrl-C saves a checkpoint and prints the command that resumes.
"""
from __future__ import annotations

import argparse
import functools
import importlib
import importlib.util
import json
import os
import re
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_lpt import plots
from torchrl_lpt.checkpoint import atomic_save
from torchrl_lpt.config import apply_overrides
from torchrl_lpt.data import CropToLongest, TrajectoryDataset, minari_io
from torchrl_lpt.diagnostics import diagnose_dataset, unstable_guidance
from torchrl_lpt.distributed import launched_by_torchrun, setup as setup_distributed
from torchrl_lpt.eval import aggregate_seeds, evaluate
from torchrl_lpt.factory import dataset_spec, make_actor, plan_starts, resolve_target, return_scale
from torchrl_lpt.generators import GENERATORS, get_generator
from torchrl_lpt.langevin import check_plan_target
from torchrl_lpt.presets import fit_horizon, get_preset, preset_for
from torchrl_lpt.train import TrainingRun

# CPU-sized overrides of a preset (--profile small): narrower, 16-d latent tokens, small batches,
# fewer Langevin steps for chains started from noise. The paper's sizes need a GPU.
SMALL = dict(hidden=64, n_heads=4, latent_dim=16, batch_size=16, langevin_steps=4, train_steps=250)
SMALL_DT = dict(hidden=64, n_layers=2, n_heads=1, batch_size=64, train_steps=600)
# The small profile's generator is never shallower than its DT baseline, so that the two are compared
# at one depth; with the paper's one layer (maze2d-umaze) LPT scored below the same model with two on
# both U-mazes, 5 + 5 seeds (docs/example.md, "A second generator layer, confirmed", which also says
# what the second layer costs the plan). `n_layers=1` restores the paper's depth.
SMALL_MIN_LAYERS = SMALL_DT["n_layers"]
# Baselines on the same trajectories (torchrl_lpt.baselines; docs/baselines.md): --baseline NAME ->
# (table label, module, config-override prefix, small-profile config, DT conditioning).
BASELINES = {
    "dt": ("DT-final", "dt", "dt.", SMALL_DT, "final"),  # final return at every step (delayed-reward setting)
    "dt-rtg": ("DT-RTG", "dt", "dt.", SMALL_DT, "rtg"),  # the standard return-to-go DT (step-wise rewards)
    "bc": ("BC", "bc", "bc.", dict(train_steps=2000), None),
    "cql": ("CQL", "cql", "cql.", None, None),
    "iql": ("IQL", "iql", "iql.", None, None),
}
# Baselines that learn from the step-wise rewards (the others see the final return or no return at all,
# so delayed rewards leave their data unchanged, as they leave LPT's).
USES_REWARDS = ("dt-rtg", "cql", "iql")


# ----------------------------------------------------------------------------- 1. run config
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--dataset", default="maze2d-umaze",
                   help=f"a generator ({', '.join(sorted(GENERATORS))}) or a local Minari dataset id")
    p.add_argument("--dataset-steps", type=int, default=30_000, help="size of a generated dataset (transitions)")
    p.add_argument("--ref-episodes", type=int, default=None,
                   help="episodes per policy for a generated dataset's reference scores (default: the generator's)")
    p.add_argument("--root", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--heldout-fraction", type=float, default=0.1,
                   help="trajectories held out of training for the plan diagnostics (0: diagnose on training data)")
    p.add_argument("--preset", default=None, help="LPT preset (default: from the dataset id)")
    p.add_argument("--profile", choices=("small", "paper"), default="small")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--steps", type=int, default=None, help="gradient steps (default: the config's train_steps)")
    p.add_argument("--target-return", default=None,
                   help="planning target y: a number, 'data_max' (default: the best training return), 'ref_max' or 'env_target' (the preset's official target)")
    p.add_argument("--eval-every", type=int, default=0, help="evaluate LPT every N steps during training (0: off)")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--n-envs", type=int, default=10)
    p.add_argument("--parallel", action="store_true", help="ParallelEnv workers instead of a SerialEnv")
    p.add_argument("--baseline", action="append", default=[], choices=sorted(BASELINES),
                   help="also train and score a baseline on the same trajectories (repeatable): dt (final-return "
                        "DT), dt-rtg (return-to-go DT), bc, cql, iql")
    p.add_argument("--rewards", choices=("dense", "delayed", "both"), default="dense",
                   help="step rewards the reward-based baselines (dt-rtg, cql, iql) learn from: the data's (dense), "
                        "each trajectory's total moved to its last step (delayed, the DT paper's delayed-reward "
                        "setting), or both, side by side; LPT, DT-final and BC see the same data either way")
    p.add_argument("--out", default="runs/lpt_d4rl", help="output folder (checkpoints, logs, table, plots)")
    p.add_argument("--resume", action="store_true", help="continue each seed from its checkpoint")
    p.add_argument("--force", action="store_true", help="delete the run already in --out (checkpoints, logs, "
                   "table, plots) and start afresh")
    p.add_argument("--logger", default="csv", choices=["csv", "tensorboard", "wandb", "none"])
    p.add_argument("--device", default=None, help="train LPT on this device, e.g. cuda (evaluation stays on the CPU)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per process (1 avoids spin-waits on "
                   "shared CPUs)")
    p.add_argument("--bf16", action="store_true", help="train LPT under bfloat16 autocast (docs/scaling.md)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("overrides", nargs="*", help="key=value (LPTConfig) or dt.key=value (DTConfig)")
    args = p.parse_args(argv)
    if not 0 <= args.heldout_fraction < 1:
        p.error(f"--heldout-fraction must be in [0, 1), got {args.heldout_fraction}")
    bad = [o for o in args.overrides if "=" not in o]
    if bad:
        p.error(f"overrides must be key=value, got {bad}")
    if min(args.seeds) < 0 or len(set(args.seeds)) != len(args.seeds):
        p.error(f"--seeds must be distinct integers >= 0 (they seed gymnasium envs), got {args.seeds}")
    for flag, low in (("dataset_steps", 1), ("ref_episodes", 1), ("steps", 0), ("eval_every", 0),
                      ("eval_episodes", 1), ("n_envs", 1), ("threads", 1)):
        value = getattr(args, flag)
        if value is not None and value < low:
            p.error(f"--{flag.replace('_', '-')} must be >= {low}, got {value}")
    if args.rewards != "dense" and not set(args.baseline) & set(USES_REWARDS):
        p.error(f"--rewards {args.rewards} changes only what the reward-based baselines learn from "
                f"({', '.join(USES_REWARDS)}): add one with --baseline, or drop --rewards")
    if args.resume and args.force:
        p.error("--resume continues the run in --out and --force deletes it: pass one of them")
    needs = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(args.logger)
    if needs and importlib.util.find_spec(needs) is None:
        p.error(f"--logger {args.logger} needs the {needs} package (pip install {needs}), or use --logger csv")
    needs_dt = [b for b in args.baseline if BASELINES[b][1] == "dt"]
    if needs_dt and importlib.util.find_spec("transformers") is None:
        p.error(f"--baseline {needs_dt[0]} needs transformers: pip install -e '.[dt]'")
    if not args.no_plots:
        try:
            plots.require_plots()
        except ImportError as err:
            p.error(f"{err} (or pass --no-plots)")
    return args


def check_inputs(args) -> None:
    """What parse_args cannot see, checked before any work: the dataset exists (a generator or a
    local Minari id), and the preset, the overrides and the planning target make a config."""
    env_spec, refs = None, (0.0, 1.0)  # generators write reference scores
    if args.dataset not in GENERATORS:
        if not minari_io.dataset_exists(args.dataset, args.root):
            raise minari_io.missing_dataset_error(args.dataset, args.root)
        meta = minari_io.read_metadata(args.dataset, args.root)  # no episode is read
        env_spec = meta.get("eval_env_spec") or meta.get("env_spec")
        lo, hi = meta.get("ref_min_score"), meta.get("ref_max_score")
        refs = None if lo is None or hi is None else (lo, hi)
    cfg, _ = make_config(args, args.dataset, env_spec)
    resolve_target(args.target_return, cfg, {"return_max": 0.0}, refs)


RUN_FILES = ("results.md", "results.json", "maze_trajectories.png", "latent_tsne.png")


def previous_run(out: Path) -> list[Path]:
    """What a run left in ``out``: the table, the figures, ``seed*/`` (checkpoints, logs) and ``wandb/``."""
    if not out.is_dir():
        return []
    return [out / f for f in RUN_FILES if (out / f).exists()] + sorted(
        d for d in out.iterdir() if d.is_dir() and (re.fullmatch(r"seed\d+", d.name) or d.name == "wandb"))


def prepare_run_folder(out: Path, args) -> None:
    """One run per folder: continue it (--resume), replace it (--force), or refuse."""
    found = previous_run(out)
    if not found or args.resume:
        return
    names = ", ".join(f.name for f in found)
    if not args.force:
        raise FileExistsError(f"{out} already holds a run ({names}); pass --resume to continue it, --force to "
                              "delete it and start afresh, or --out DIR for another folder")
    for f in found:
        shutil.rmtree(f) if f.is_dir() else f.unlink()
    print(f"--force: deleted the previous run in {out} ({names})")


# ------------------------------------------------------------------------------- 2. data
def load_dataset(args) -> tuple[TrajectoryDataset, str]:
    """Generate the dataset on first use (generators) or read it from the local Minari root."""
    if args.dataset in GENERATORS:
        extra = {} if args.ref_episodes is None else {"ref_episodes": args.ref_episodes}
        path = get_generator(args.dataset).generate(args.dataset, steps=args.dataset_steps, root=args.root, **extra)
        dataset_id = json.loads((Path(path) / "data" / "metadata.json").read_text())["dataset_id"]
    else:
        dataset_id = args.dataset
    return TrajectoryDataset.from_minari(dataset_id, root=args.root), dataset_id


def _minari_eval_env(dataset_id: str, root):
    """Eval env of a Minari dataset (``recover_environment(eval_env=True)``), flattened like the data."""
    from torchrl.envs import GymWrapper, TransformedEnv

    from torchrl_lpt.data import flatten_transform, load_minari_dataset

    env = load_minari_dataset(dataset_id, root).recover_environment(eval_env=True)
    return TransformedEnv(GymWrapper(env), flatten_transform(env.observation_space))


def env_factory(dataset: TrajectoryDataset, dataset_id: str, root):
    """A picklable env factory for evaluation, and the maze name when it is one of ours."""
    if dataset.metadata.get("generator") == "maze2d":
        from torchrl_lpt.envs.pointmaze import make_pointmaze_torchrl_env

        name = dataset.metadata["name"]
        return functools.partial(make_pointmaze_torchrl_env, name), name
    if dataset.metadata.get("kitchen_tasks"):  # D4RL's kitchen protocol, patched for mujoco 4 (docs/data.md)
        from torchrl_lpt.envs.kitchen import make_kitchen_torchrl_env

        return functools.partial(make_kitchen_torchrl_env, tuple(dataset.metadata["kitchen_tasks"])), None
    return functools.partial(_minari_eval_env, dataset_id, root), None


# ------------------------------------------------------------------------ 3. preset + target
def make_config(args, dataset_id: str, env_spec=None):
    """The LPT config (preset, profile, ``key=value``) and one config per asked baseline (``dt.key=value``, ...)."""
    prefixes = {b[2] for b in BASELINES.values()}
    lpt_over = [o for o in args.overrides if not any(o.startswith(pre) for pre in prefixes)]
    cfg = get_preset(args.preset) if args.preset else preset_for(dataset_id, env_spec=env_spec)
    cfg = fit_horizon(cfg, env_spec)  # the evaluation horizon of the dataset's env, when it has one
    if args.profile == "small":
        cfg = apply_overrides(cfg, dict(SMALL, n_layers=max(cfg.n_layers, SMALL_MIN_LAYERS)))
    cfg = apply_overrides(cfg, lpt_over)
    baseline_cfgs = {}
    for name in dict.fromkeys(args.baseline):
        label, module, prefix, small, conditioning = BASELINES[name]
        over = [o[len(prefix):] for o in args.overrides if o.startswith(prefix)]
        if conditioning is not None:
            over = [f"conditioning={conditioning}"] + over
        make = getattr(importlib.import_module(f"torchrl_lpt.baselines.{module}"), f"{module}_config")
        baseline_cfgs[name] = make(small if args.profile == "small" else None, over)
    return cfg, baseline_cfgs


def make_logger(kind: str, out: Path, name: str):
    if kind == "none":
        return None
    from torchrl.record.loggers import get_logger

    return get_logger(kind, logger_name=str(out), experiment_name=name)


# --------------------------------------------------------------------------- 4. one seed
def run_seed(seed, args, dataset, dataset_id, cfg, baseline_cfgs, target, make_env, out: Path, heldout=None,
             main_rank: bool = True) -> dict | None:
    """Train one seed (data-parallel under torchrun), then evaluate it on rank 0; other ranks return None."""
    seed_dir = out / f"seed{seed}"
    ckpt = seed_dir / "checkpoint.pt"
    max_steps = cfg.max_episode_steps or 1000
    eval_kw = dict(episodes=args.eval_episodes, n_envs=args.n_envs, ref_scores=dataset.ref_scores,
                   max_steps=max_steps, parallel=args.parallel)

    def periodic_eval(step, loss, chains):
        # cfg.plan_init's start: the best chain, or the posteriors of the trajectories near the target
        starts = plan_starts(cfg, chains, dataset.returns, loss=loss, dataset=dataset, targets=[target])
        actor = make_actor(loss, cfg, target_return=target, **starts)
        metrics = evaluate(actor, make_env, seed=10_000 + seed, **eval_kw).summary()
        # the plan diagnostics as training goes (logged as diag/*): is the posterior collapsing?
        d = diagnose_dataset(loss, dataset, heldout=heldout, target_return=target, plan_init=starts["init_chain"],
                             plan_bank=starts["plan_bank"], plan_bank_k=cfg.plan_bank_k, n_traj=32, n_top=8,
                             plan_bank_start_k=cfg.plan_bank_start_k,
                             plan_steps=cfg.plan_langevin_steps, plan_step_size=cfg.plan_step_size, seed=seed)
        return metrics | {f"diag/{k}": v for k, v in d.to_dict().items() if k != "n_traj"}

    # Algorithm 1. TrainingRun builds the model, optimizer and replay buffer (with a chain per trajectory),
    # resumes a checkpoint, and around each step logs, evaluates (periodic_eval) and checkpoints; Ctrl-C
    # stops after a whole step, saved. Under torchrun each rank samples its shard and mle_step all-reduces.
    run = TrainingRun(dataset, cfg, steps=args.steps, seed=seed, checkpoint=ckpt, resume=args.resume,
                      checkpoint_every=max(1, lpt_steps(args, cfg) // 10),
                      eval_fn=periodic_eval if args.eval_every else None, eval_every=args.eval_every,
                      logger=make_logger(args.logger, out, f"seed{seed}") if main_rank else None, progress=True,
                      device=args.device, bf16=args.bf16)
    for _ in run:
        sample = run.replay_buffer.sample()  # whole trajectories tau, their return y and stored chain z0
        loss_out = run.posterior(sample)  # Langevin posterior z0 ~ p(z0 | tau, y), N steps, inside LPTLoss
        run.mle_step(loss_out, sample)  # MLE gradient step on alpha, beta, gamma at the sampled (detached) z0
        run.write_back_chains(sample, loss_out)  # persistent chains: where each trajectory's next visit starts
    result = run.finish()  # the last evaluation and checkpoint -> TrainResult (model, chains, history)
    train_time = result.wall_time  # summed over the runs a resumed one continues
    if not main_rank:
        return None
    starts = plan_starts(cfg, result.chains(), dataset.returns, loss=result.loss, dataset=dataset, targets=[target])
    # does the plan carry information? (posterior collapse check, torchrl_lpt.diagnostics)
    # (one set of posterior chains, one plan per guidance weight: LPT's and LPT-EI's)
    diagnostics = dict(zip(("LPT", "LPT-EI"), diagnose_dataset(
        result.loss, dataset, heldout=heldout, target_return=target,
        guidance_weight=(cfg.guidance_weight, cfg.guidance_weight_ei), plan_init=starts["init_chain"],
        plan_bank=starts["plan_bank"], plan_bank_k=cfg.plan_bank_k, plan_steps=cfg.plan_langevin_steps,
        plan_bank_start_k=cfg.plan_bank_start_k,
        plan_step_size=cfg.plan_step_size, seed=seed)))
    print(f"seed {seed} plan diagnostics ({'held-out' if heldout is not None else 'training'} trajectories): "
          + diagnostics["LPT"].format())
    warning = unstable_guidance(diagnostics["LPT"], diagnostics["LPT-EI"], float(dataset.returns.float().std()))
    if warning:
        print(f"warning: seed {seed}, LPT-EI: {warning}")
    scores, rollouts = {}, {}
    for label, w in (("LPT", cfg.guidance_weight), ("LPT-EI", cfg.guidance_weight_ei)):
        actor = make_actor(result.loss, cfg, target_return=target, guidance_weight=w, **starts)
        res = evaluate(actor, make_env, seed=seed, keep_rollouts=True, **eval_kw)
        scores[label], rollouts[label] = res, res.rollouts
        print(f"seed {seed} {label} (w={w}): {res.score_label} {res.score:.1f}, return {res.returns.mean():.1f}"
              + ("" if res.success is None else f", success {res.success.mean():.0%}") + f" [{res.wall_time:.0f}s]")
    baseline_time = {}
    for name, bcfg, label, data in baseline_runs(baseline_cfgs, dataset, args.rewards):
        module = BASELINES[name][1]
        train_fn = getattr(importlib.import_module(f"torchrl_lpt.baselines.{module}"), f"train_{module}")
        t1 = time.perf_counter()
        res = train_fn(data, bcfg, seed=seed, progress=True)
        baseline_time[label] = time.perf_counter() - t1
        atomic_save(res.state_dict(), seed_dir / f"{name}{'-delayed' if label.endswith('(delayed)') else ''}.pt")
        policy = res.policy(target) if module == "dt" else res.policy()
        scores[label] = evaluate(policy, make_env, seed=seed, **eval_kw)
        print(f"seed {seed} {label}: {scores[label].score_label} {scores[label].score:.1f} "
              f"[train {baseline_time[label]:.0f}s]")
    if not args.no_plots:
        plots.learning_curve(result.history, seed_dir / "learning_curve.png", title=f"{dataset_id} seed {seed}")
    return {"scores": scores, "rollouts": rollouts, "result": result, "train_time": train_time,
            "baseline_time": baseline_time,
            "diagnostics": diagnostics, "guidance_warning": warning}


def baseline_runs(baseline_cfgs: dict, dataset, rewards: str):
    """``(name, config, table label, data)`` per baseline run: a reward-based baseline (:data:`USES_REWARDS`)
    learns from the dense rewards, the delayed ones (:meth:`~torchrl_lpt.data.TrajectoryDataset.delayed_rewards`)
    or, with ``rewards="both"``, each in turn; ``dataset=None`` lists the runs without data."""
    delayed = None
    for name, bcfg in baseline_cfgs.items():
        label = BASELINES[name][0]
        if name not in USES_REWARDS or rewards in ("dense", "both"):
            yield name, bcfg, label, dataset
        if name in USES_REWARDS and rewards in ("delayed", "both"):
            if delayed is None and dataset is not None:
                delayed = dataset.delayed_rewards()
            yield name, bcfg, f"{label} (delayed)", delayed


# ------------------------------------------------------------------------- 5. table + plots
def score_meaning(dataset, meta: dict) -> str:
    """What the numbers of the table mean: the score's 0 and 100, and the budget behind them."""
    refs = dataset.ref_scores
    if refs is None:
        scale = "Scores are raw returns: the dataset carries no reference scores."
    else:
        who = ("the waypoint controller that generated the data" if dataset.metadata.get("generator") == "maze2d"
               else "the dataset's reference (expert) policy")
        scale = (f"Normalized score = 100 (R - ref_min) / (ref_max - ref_min): 0 is a random policy, 100 is {who} "
                 f"(ref_min {refs[0]:.2f}, ref_max {refs[1]:.2f}: their mean returns on the evaluation env, "
                 "from the dataset's metadata).")
    return (scale + f" Budget: {meta['train_steps']} gradient steps, {meta.get('profile', '?')} profile; a small "
            "CPU budget gives small scores, so compare the methods within this table, not with the paper's.")


def budgets(per_seed: dict, meta: dict) -> str:
    """Each method's training budget and its measured wall time, for the table."""
    runs = list(per_seed.values())
    parts = [f"LPT {meta['train_steps']} x {meta['batch_size']} trajectories "
             f"({np.mean([r['train_time'] for r in runs]):.0f} s)"]
    for label, (steps, batch, unit) in meta.get("baseline_budgets", {}).items():
        times = [r["baseline_time"][label] for r in runs if label in r["baseline_time"]]
        parts.append(f"{label} {steps} x {batch} {unit} ({np.mean(times):.0f} s)" if times else f"{label} {steps}")
    return "; ".join(parts)


def write_table(out: Path, dataset, dataset_id, cfg, target, per_seed: dict, meta: dict) -> str:
    agg = {m: aggregate_seeds([per_seed[s]["scores"][m] for s in per_seed])
           for m in next(iter(per_seed.values()))["scores"]}
    label = next(iter(agg.values()))["score_label"]

    def spread(a, key, fmt):  # one seed has no spread: "n/a", not a measured 0
        return f"{fmt(a[key + '_mean'])} ± " + (fmt(a[key + "_std"]) if a["n_seeds"] > 1 else "n/a")

    lines = [f"## {dataset_id}: {label}, mean ± std over seeds {list(per_seed)}", "", score_meaning(dataset, meta), "",
             f"n_traj={len(dataset)}, steps={int(dataset.lengths.sum())}, target y={target:g}, "
             f"{meta['episodes']} episodes per seed, {meta['train_steps']} gradient steps", "",
             "Budgets (gradient steps x batch; mean training wall time per seed): " + budgets(per_seed, meta), "",
             "| method | score | 95 % CI of the mean (bootstrap over seeds) | return | success |",
             "| --- | --- | --- | --- | --- |"]
    for m, a in agg.items():
        succ = spread(a, "success", "{:.0%}".format) if "success_mean" in a else "-"
        lo, hi = a["score_ci95"]
        ci = "n/a (one seed)" if lo != lo else f"[{lo:.1f}, {hi:.1f}]"
        lines.append(f"| {m} | {spread(a, 'score', '{:.1f}'.format)} | {ci} | {spread(a, 'return', '{:.1f}'.format)} "
                     f"| {succ} |")
    gains = [v["diagnostics"]["LPT"] for v in per_seed.values()]
    lines += ["", f"Plan information gain (does the generator use z?): "
              f"{np.mean([d.info_gain for d in gains]):+.4f} nats/step own posterior vs prior z, "
              f"{np.mean([d.info_gain_future for d in gains]):+.4f} for a plan inferred from the first half "
              f"of a trajectory on its second half; planned z on the top trajectories "
              f"{np.mean([d.plan_gain_top for d in gains]):+.4f} nats/step (0 = the plan is ignored; another "
              f"top trajectory's posterior: {np.mean([d.posterior_gain_top_other for d in gains]):+.4f}, "
              f"their own: {np.mean([d.posterior_gain_top for d in gains]):+.4f}; torchrl_lpt.diagnostics)"]
    lines += [f"\n**Warning (seed {seed}, LPT-EI):** {v['guidance_warning']}"
              for seed, v in per_seed.items() if v.get("guidance_warning")]
    table = "\n".join(lines)
    (out / "results.md").write_text(table + "\n")
    payload = {"dataset": dataset_id, "score_label": label, "target_return": target, "config": cfg.to_dict(),
               "aggregate": agg, **meta,
               "per_seed": {str(s): {m: {"score": r.score, "returns": r.returns.tolist(),
                                         "success": None if r.success is None else r.success.tolist()}
                                     for m, r in v["scores"].items()} | {"train_time_s": v["train_time"],
                                                                        "baseline_time_s": v["baseline_time"],
                                                                        "diagnostics": {m: d.to_dict() for m, d in
                                                                                        v["diagnostics"].items()}}
                            for s, v in per_seed.items()}}
    (out / "results.json").write_text(json.dumps(payload, indent=2, default=float))
    return table


def figures(out: Path, dataset, maze_name, run: dict, n: int = 10) -> None:
    result = run["result"]
    if maze_name is not None:
        order = torch.argsort(dataset.returns, descending=True)[: n // 2].tolist()
        order += torch.randperm(len(dataset))[: n - len(order)].tolist()
        train_xy = [dataset.data["observation"][i, : int(dataset.lengths[i]), :2].numpy() for i in order]
        roll = run["rollouts"]["LPT"][0]
        done = roll["next", "done"].squeeze(-1)
        xy = []
        for e in range(min(n, roll.shape[0])):
            stop = int(done[e].nonzero()[0]) + 1 if done[e].any() else done.shape[1]
            xy.append(roll["observation"][e, :stop, :2].numpy())
        plots.maze_trajectories(maze_name, train_xy, xy, out / "maze_trajectories.png")
    idx = torch.randperm(len(dataset))[:200]
    batch = CropToLongest()(dataset.data[idx])  # the step keys cut to the longest of the 200
    loss = result.loss
    z0_train = plots.posterior_z0(loss, batch)
    roll = run["rollouts"]["LPT"][0]
    z0_plan = roll["next", "lpt_z0"][:, 0]
    with torch.no_grad():
        z_train, z_plan = loss.latent(z0_train), loss.latent(z0_plan)
    plots.latent_tsne(z0_train, z0_plan, z_train, z_plan, out / "latent_tsne.png",
                      train_returns=batch["return"].numpy())


def main(argv=None) -> dict | None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    check_inputs(args)  # before any work: a bad argument must not cost a dataset or a training run
    ddp = setup_distributed(args.device)  # None unless launched by torchrun with several ranks
    main_rank = ddp is None or ddp.is_main

    def prepare():
        prepare_run_folder(out, args)
        out.mkdir(parents=True, exist_ok=True)
        load_dataset(args)  # generates the data on first use

    t_start = time.perf_counter()  # the one wall clock: printed at the end and stored as wall_time_s
    if ddp is not None:  # rank 0 alone touches the folder and the data; its error stops every rank
        ddp.broadcast_from_main(prepare)
    else:
        prepare_run_folder(out, args)
        out.mkdir(parents=True, exist_ok=True)
    dataset, dataset_id = load_dataset(args)
    heldout = None
    if args.heldout_fraction > 0:
        dataset, heldout = dataset.split(args.heldout_fraction, seed=0)
    env_spec = dataset.metadata.get("eval_env_spec") or dataset.metadata.get("env_spec")
    cfg, baseline_cfgs = make_config(args, dataset_id, env_spec)
    if args.rewards != "dense":
        dataset.delayed_rewards()  # no step rewards in the data: a clear error now, not after training LPT
    target = resolve_target(args.target_return, cfg, {"return_max": float(dataset.returns.max())},
                            dataset.ref_scores)
    check_plan_target(target, dataset.return_loc, return_scale(dataset_spec(dataset), cfg))
    make_env, maze_name = env_factory(dataset, dataset_id, args.root)
    if main_rank:
        print(f"{dataset!r}\npreset {cfg.name} ({args.profile}): K={cfg.context_length} layers={cfg.n_layers} "
              f"hidden={cfg.hidden} latent={cfg.latent_shape} batch={cfg.batch_size}"
              + (f" ({ddp.world_size} ranks of {cfg.batch_size // ddp.world_size})" if ddp else "")
              + f"; target y={target:g}; ref scores {dataset.ref_scores or 'none (raw returns)'}")
    per_seed = {}
    meta = {"episodes": args.eval_episodes, "profile": args.profile,
            "train_steps": lpt_steps(args, cfg),
            "guidance_weight_ei": cfg.guidance_weight_ei, "dataset_steps": int(dataset.lengths.sum()),
            "batch_size": cfg.batch_size,
            "baseline_budgets": {label: (bcfg.train_steps, bcfg.batch_size,
                                         "windows" if BASELINES[name][1] == "dt" else "transitions")
                                 for name, bcfg, label, _ in baseline_runs(baseline_cfgs, None, args.rewards)}}
    for seed in args.seeds:
        per_seed[seed] = run_seed(seed, args, dataset, dataset_id, cfg, baseline_cfgs, target, make_env, out, heldout,
                                  main_rank)
        if not main_rank:
            continue
        meta["wall_time_s"] = time.perf_counter() - t_start
        table = write_table(out, dataset, dataset_id, cfg, target, per_seed, meta)  # after every seed
    if not main_rank:
        return None
    if not args.no_plots:
        print("figures: learning curves, maze trajectories, and a t-SNE of up to 200 posterior and the planned "
              "latents (the posterior needs Langevin runs: a minute or two on a CPU; --no-plots skips this) ...",
              flush=True)
        t_fig = time.perf_counter()
        figures(out, dataset, maze_name, per_seed[args.seeds[0]])
        meta["figures_time_s"] = time.perf_counter() - t_fig
        print(f"figures done in {meta['figures_time_s']:.0f}s")
    meta["wall_time_s"] = time.perf_counter() - t_start
    table = write_table(out, dataset, dataset_id, cfg, target, per_seed, meta)  # wall_time_s: the whole run
    print("\n" + table + f"\n\nwall time {meta['wall_time_s']:.0f}s (data to figures; results.json "
          f"wall_time_s); written to {out}/results.md, results.json" + ("" if args.no_plots else ", *.png"))
    return {"table": table, "out": out, "per_seed": per_seed}


def lpt_steps(args, cfg) -> int:
    """LPT's gradient steps: ``--steps``, else the config's (``--steps 0`` is a baseline-only run, LPT untrained)."""
    return cfg.train_steps if args.steps is None else args.steps


def resume_command(argv) -> str:
    """The command line that continues an interrupted run: the same arguments, with --resume (under torchrun:
    torchrun with this node's process count; a multi-node run adds its own rendezvous options)."""
    script = os.path.relpath(__file__)
    args = ["--resume"] + [a for a in argv if a not in ("--resume", "--force")]
    launcher = ["python"]
    if launched_by_torchrun():
        launcher = ["torchrun", "--nproc_per_node", os.environ.get("LOCAL_WORLD_SIZE", os.environ["WORLD_SIZE"])]
    return shlex.join([*launcher, script if not script.startswith("..") else __file__, *args])


def cli(argv=None) -> int:
    """``main`` for a terminal: bad input is one ``error:`` line (exit 2); Ctrl-C saves and says how to resume."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        main(argv)
    except KeyboardInterrupt as err:
        if int(os.environ.get("RANK", "0")) == 0:  # under torchrun every rank stops; one says how to go on
            print(f"\ninterrupted{f' ({err})' if str(err) else ''}. Continue with:\n  {resume_command(argv)}",
                  file=sys.stderr)
        return 130
    except (KeyError, ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"error: {err.args[0] if err.args else err}", file=sys.stderr)
        return 2
    finally:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(cli())
