"""Latent Plan Transformer, end to end: data -> train -> plan -> evaluate -> table + plots.

Reads top to bottom: (1) parse the run config (only the standard library is imported until the
arguments are parsed, so that --help answers at once), (2) get the data (generate a maze on first
use, or read a local Minari dataset), (3) pick the preset and the planning target, (4) per seed:
Algorithm 1's loop (Langevin posterior, MLE step, chain write-back; torchrl_lpt.train.TrainingRun does
resume, Ctrl-C / SIGTERM, logging, evaluation and checkpoints around it), then evaluate LPT (w=1),
LPT-EI (w=guidance_weight_ei) and optionally the baselines, (5) write the score table (Markdown +
JSON), the figures and a plain summary.

Under torchrun every rank trains its shard of the trajectories (TrainingRun is data-parallel,
torchrl_lpt.distributed); rank 0 alone prepares the run folder and the data (the others wait, then
read it), evaluates, writes the table and the figures.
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
import signal
import sys
import time
from pathlib import Path

DESCRIPTION = """\
Train the Latent Plan Transformer (LPT) on a dataset of trajectories, plan and act with it
in the dataset's env, and score it, optionally against baselines trained on the same data."""

EPILOG = """\
examples:
  python examples/lpt_d4rl.py                  maze2d-umaze: generate 30k steps, train, evaluate (minutes)
  python examples/lpt_d4rl.py --dataset maze2d-medium --dataset-steps 200000 --seeds 0 1 2 --baseline dt
  python examples/lpt_d4rl.py --dataset mujoco/hopper/medium-v0 --profile paper train_steps=50000
  python examples/lpt_d4rl.py --out runs/x --resume    continue from runs/x/seed*/checkpoint.pt
  python examples/lpt_d4rl.py --out runs/x --force     delete the run in runs/x and start afresh
  torchrun --standalone --nproc_per_node 2 examples/lpt_d4rl.py    data-parallel (docs/scaling.md)

overrides:
  After the flags, key=value pairs change the preset's LPT config (hidden=64 lr=3e-4), and
  dt.key=value, bc.key=value, cql.key=value, iql.key=value the baselines' configs. --list-overrides
  prints every key with its value for this dataset and profile. --profile small (the default)
  shrinks the preset so that it trains on a CPU, with a generator of at least two layers
  (n_layers=1 keeps maze2d-umaze's one); --profile paper keeps the paper's sizes.

stopping:
  Ctrl-C (SIGINT) or kill PID (SIGTERM) during training saves a checkpoint after the step in
  progress and prints the command that resumes (exit 130 / 143). A job started with '&' from a
  script has SIGINT ignored: stop it with kill PID.

Every argument is checked before any work. Output: RUN/results.md, results.json, figures, and a
plain summary at the end (--verbose adds every diagnostic, explained). docs/example.md has more."""

# CPU-sized overrides of a preset (--profile small): narrower, 16-d latent tokens, small batches,
# fewer Langevin steps for chains started from noise. The paper's sizes need a GPU.
SMALL = dict(hidden=64, n_heads=4, latent_dim=16, batch_size=16, langevin_steps=4, train_steps=250)
SMALL_DT = dict(hidden=64, n_layers=2, n_heads=1, batch_size=64, train_steps=600)
# The small profile's generator is never shallower than its DT baseline, so that the two are compared
# at one depth; with the paper's one layer (maze2d-umaze) LPT scored below the same model with two on
# both U-mazes, 5 + 5 seeds (docs/results.md, "maze2d-umaze" and "The stitching probe", seeds 5-9 confirming
# the choice made on 0-4). `n_layers=1` restores the paper's depth.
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
def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: --help imports neither torch nor torchrl)."""
    p = argparse.ArgumentParser(prog="python examples/lpt_d4rl.py", description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    data = p.add_argument_group("data")
    data.add_argument("--dataset", metavar="ID", default="maze2d-umaze",
                      help="a generator's name, generated on first use (python -m torchrl_lpt.data list shows them), "
                           "or the id of a Minari dataset under --root (default: %(default)s)")
    data.add_argument("--dataset-steps", metavar="N", type=int, default=30_000,
                      help="transitions in a generated dataset (default: %(default)s)")
    data.add_argument("--ref-episodes", metavar="N", type=int, default=None,
                      help="episodes per policy for a generated dataset's reference scores (default: the generator's)")
    data.add_argument("--root", metavar="DIR", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    data.add_argument("--heldout-fraction", metavar="F", type=float, default=0.1,
                      help="fraction of the trajectories held out of training to check the plan on (0: check it on "
                           "the training data; default: %(default)s)")
    model = p.add_argument_group("model and training")
    model.add_argument("--preset", metavar="NAME", default=None,
                       help="LPT preset: model sizes and planning defaults (default: picked from the dataset id or its "
                            "env; the run prints which and why)")
    model.add_argument("--profile", choices=("small", "paper"), default="small",
                       help="small: a CPU-sized model, a few minutes of training (default); paper: the paper's sizes "
                            "(a GPU's work)")
    model.add_argument("--list-overrides", action="store_true",
                       help="print every key=value override with its value for this dataset and profile, and exit")
    model.add_argument("--seeds", metavar="N", type=int, nargs="+", default=[0],
                       help="train and evaluate one model per seed; the table reports the mean and spread over seeds "
                            "(default: 0)")
    model.add_argument("--steps", metavar="N", type=int, default=None, help="gradient steps (default: the config's train_steps)")
    model.add_argument("--device", metavar="DEVICE", default=None,
                       help="train LPT on this device, e.g. cuda (evaluation stays on the CPU)")
    model.add_argument("--threads", metavar="N", type=int, default=1,
                       help="torch threads per process (default 1: avoids spin-waits on shared CPUs)")
    model.add_argument("--bf16", action="store_true", help="train LPT under bfloat16 autocast (docs/scaling.md)")
    plan = p.add_argument_group("planning and evaluation")
    plan.add_argument("--target-return", metavar="Y", default=None,
                      help="the return y LPT plans for: a number in the data's units, 'data_max' (the best return in "
                           "the training data, the default), 'ref_max' (the expert's) or 'env_target' (the preset's)")
    plan.add_argument("--eval-episodes", metavar="N", type=int, default=10,
                      help="episodes per method and seed in the final evaluation (default: %(default)s)")
    plan.add_argument("--n-envs", metavar="N", type=int, default=10,
                      help="envs stepped side by side during evaluation (default: %(default)s)")
    plan.add_argument("--parallel", action="store_true",
                      help="run those envs in worker processes (ParallelEnv) instead of one (SerialEnv)")
    plan.add_argument("--eval-every", metavar="N", type=int, default=0,
                      help="also evaluate LPT every N training steps (default 0: only at the end)")
    plan.add_argument("--baseline", action="append", default=[], choices=sorted(BASELINES),
                      help="also train and score a baseline on the same trajectories (repeatable): dt (final-return "
                           "DT), dt-rtg (return-to-go DT), bc, cql, iql")
    plan.add_argument("--rewards", choices=("dense", "delayed", "both"), default="dense",
                      help="step rewards the reward-based baselines (dt-rtg, cql, iql) learn from: the data's "
                           "(dense), each trajectory's total moved to its last step (delayed, the DT paper's "
                           "delayed-reward setting), or both, side by side; LPT, DT-final and BC see the same data "
                           "either way")
    out = p.add_argument_group("output")
    out.add_argument("--out", metavar="DIR", default="runs/lpt_d4rl", help="output folder: checkpoints, logs, table, figures "
                     "(default: %(default)s)")
    out.add_argument("--resume", action="store_true", help="continue each seed of the run in --out from its "
                     "checkpoint")
    out.add_argument("--force", action="store_true", help="delete the run already in --out (checkpoints, logs, "
                     "table, figures) and start afresh")
    out.add_argument("--logger", default="csv", choices=["csv", "tensorboard", "wandb", "none"],
                     help="where the training curves are logged, under --out (default: %(default)s)")
    out.add_argument("--no-plots", action="store_true",
                     help="skip the figures (learning curve, maze trajectories, latent t-SNE)")
    out.add_argument("--verbose", action="store_true",
                     help="print every plan diagnostic with what it means (they are always in results.json)")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides: LPT's (hidden=64) or a baseline's (dt.hidden=64); see --list-overrides")
    return p


def parse_args(argv=None):
    p = build_parser()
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
    if not args.no_plots and not args.list_overrides:
        from torchrl_lpt import plots

        try:
            plots.require_plots()
        except ImportError as err:
            p.error(f"{err} (or pass --no-plots)")
    return args


def dataset_env_spec(args):
    """``(env spec, reference scores)`` of a Minari dataset from its metadata alone (no episode is read);
    ``(None, (0, 1))`` for a generator (it writes reference scores). Raises the not-found error."""
    from torchrl_lpt.data import minari_io
    from torchrl_lpt.generators import GENERATORS

    if args.dataset in GENERATORS:
        return None, (0.0, 1.0)
    if not minari_io.dataset_exists(args.dataset, args.root):
        raise minari_io.missing_dataset_error(args.dataset, args.root)
    meta = minari_io.read_metadata(args.dataset, args.root)
    lo, hi = meta.get("ref_min_score"), meta.get("ref_max_score")
    return meta.get("eval_env_spec") or meta.get("env_spec"), None if lo is None or hi is None else (lo, hi)


def check_inputs(args) -> None:
    """What parse_args cannot see, checked before any work: the dataset exists (a generator or a
    local Minari id), the preset, the overrides and the planning target make a config, the target is
    within reach when the data's return statistics are on disk already, and the run folder is free
    (or --resume / --force says what to do with the run in it). Nothing is read but metadata, nothing written."""
    from torchrl_lpt.planning import resolve_target

    env_spec, refs = dataset_env_spec(args)
    cfg, _ = make_config(args, args.dataset, env_spec)
    source, stored = stored_return_stats(args)
    stats = None if stored is None else stored["return_stats"]
    target = resolve_target(args.target_return, cfg, {"return_max": 0.0 if stats is None else stats["max"]}, refs)
    if stored is not None:  # the data's statistics, from its metadata: the load-time check, before the load
        scale = {None: stored["return_scale"], "std": stats["std"]}.get(cfg.return_scale, cfg.return_scale)
        check_target_range(target, source, stats, return_loc=0.0, return_scale=float(scale))
    check_run_folder(Path(args.out), args)


def stored_return_stats(args) -> tuple[str, dict | None]:
    """``(dataset id, metadata)`` with the ``return_stats`` and ``return_scale`` our generators store, when the
    dataset is on disk (a generator's: once generated); the metadata is None otherwise."""
    from torchrl_lpt.data import minari_io
    from torchrl_lpt.generators import GENERATORS, get_generator

    source = get_generator(args.dataset).dataset_id(args.dataset) if args.dataset in GENERATORS else args.dataset
    if not minari_io.dataset_exists(source, args.root):
        return source, None
    ours = minari_io.read_metadata(source, args.root).get("torchrl_lpt") or {}
    return source, ours if {"return_stats", "return_scale"} <= set(ours) else None


def check_target_range(target: float, source: str, stats: dict, *, return_loc: float, return_scale: float) -> None:
    """Refuse a planning target the model cannot plan for, in the data's units: the returns' range
    (``stats``: min, max, mean, std) and the interval planning accepts."""
    from torchrl_lpt.langevin import MAX_TARGET_SCALES, check_plan_target

    try:
        check_plan_target(target, return_loc, return_scale)
    except ValueError:
        lo, hi = return_loc - MAX_TARGET_SCALES * return_scale, return_loc + MAX_TARGET_SCALES * return_scale
        raise ValueError(
            f"--target-return {target:g} is far outside the returns of {source}: they run from {stats['min']:g} to "
            f"{stats['max']:g} (mean {stats['mean']:.3g}, std {stats['std']:.3g}), and this model plans for targets in "
            f"[{lo:g}, {hi:g}] only. Aim near the data's best return (--target-return data_max, the default); to "
            "exploit, LPT-EI plans with a larger guidance weight") from None


def check_target(target: float, dataset, cfg, source: str) -> None:
    """:func:`check_target_range` on the training data (read), before the run folder is touched."""
    from torchrl_lpt.factory import dataset_spec, return_scale

    r = dataset.returns.double()
    stats = {"min": float(r.min()), "max": float(r.max()), "mean": float(r.mean()), "std": float(r.std())}
    check_target_range(target, source, stats, return_loc=dataset.return_loc,
                       return_scale=return_scale(dataset_spec(dataset), cfg))


RUN_FILES = ("results.md", "results.json", "maze_trajectories.png", "latent_tsne.png")


def previous_run(out: Path) -> list[Path]:
    """What a run left in ``out``: the table, the figures, ``seed*/`` (checkpoints, logs) and ``wandb/``."""
    if not out.is_dir():
        return []
    return [out / f for f in RUN_FILES if (out / f).exists()] + sorted(
        d for d in out.iterdir() if d.is_dir() and (re.fullmatch(r"seed\d+", d.name) or d.name == "wandb"))


def check_run_folder(out: Path, args) -> list[Path]:
    """One run per folder: the previous run's files, which --resume continues and --force replaces;
    without either, an error (nothing is touched)."""
    found = previous_run(out)
    if found and not (args.resume or args.force):
        names = ", ".join(f.name for f in found)
        raise FileExistsError(f"{out} already holds a run ({names}); pass --resume to continue it, --force to "
                              "delete it and start afresh, or --out DIR for another folder")
    return found


def prepare_run_folder(out: Path, args) -> None:
    """Continue the run in ``out`` (--resume), replace it (--force), or refuse; then create ``out``."""
    found = check_run_folder(out, args)
    if found and args.force:
        for f in found:
            shutil.rmtree(f) if f.is_dir() else f.unlink()
        print(f"--force: deleted the previous run in {out} ({', '.join(f.name for f in found)})")
    out.mkdir(parents=True, exist_ok=True)


def lpt_override_line(cfg, name: str) -> str:
    """``  name=value``, with what the field is for where it is not plainly the recommended LPT's."""
    role, note = cfg.role(name), cfg.note(name)
    if cfg.experimental_values(name):
        role = "experimental value"
    return f"  {name}={getattr(cfg, name)!r}" + (f"  # {role}: {note}" if note else "")


def list_overrides(args) -> str:
    """Every ``key=value`` override with its value for this dataset and profile (``--list-overrides``)."""
    import dataclasses

    env_spec, _ = dataset_env_spec(args)
    cfg, baseline_cfgs = make_config(args, args.dataset, env_spec)
    lines = [f"LPT config (preset {cfg.name}, --profile {args.profile}, with your overrides): key=value"]
    lines += [lpt_override_line(cfg, f.name) for f in dataclasses.fields(cfg) if cfg.role(f.name) != "experimental"]
    lines += ["", "experimental, kept for study (not the recommended LPT; docs/model.md, 'Options'): key=value"]
    lines += [lpt_override_line(cfg, f.name) for f in dataclasses.fields(cfg) if cfg.role(f.name) == "experimental"]
    for name, bcfg in baseline_cfgs.items():
        prefix = BASELINES[name][2]
        lines += ["", f"--baseline {name}: {prefix}key=value"]
        lines += [f"  {prefix}{f.name}={getattr(bcfg, f.name)!r}" for f in dataclasses.fields(bcfg)]
    if not baseline_cfgs:
        lines += ["", "baselines (--baseline NAME) take dt.key=value, bc.key=value, cql.key=value, iql.key=value; "
                      "add --baseline NAME to list their keys"]
    return "\n".join(lines)


# ------------------------------------------------------------------------------- 2. data
def load_dataset(args) -> tuple["TrajectoryDataset", str]:
    """Generate the dataset on first use (generators) or read it from the local Minari root."""
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.generators import GENERATORS, get_generator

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


def env_factory(dataset, dataset_id: str, root):
    """A picklable env factory for evaluation, and the maze to draw: our maze's name, a PointMaze env's
    maze (any layout, from its env spec), or None."""
    if dataset.metadata.get("generator") == "maze2d":
        from torchrl_lpt.envs.pointmaze import make_pointmaze_torchrl_env

        name = dataset.metadata["name"]
        return functools.partial(make_pointmaze_torchrl_env, name), name
    if dataset.metadata.get("kitchen_tasks"):  # D4RL's kitchen protocol, patched for mujoco 4 (docs/data.md)
        from torchrl_lpt.envs.kitchen import make_kitchen_torchrl_env

        return functools.partial(make_kitchen_torchrl_env, tuple(dataset.metadata["kitchen_tasks"])), None
    from torchrl_lpt.presets import env_spec_fields

    env_id, _ = env_spec_fields(dataset.metadata.get("eval_env_spec") or dataset.metadata.get("env_spec"))
    maze = None
    if env_id and "pointmaze" in env_id.lower():
        from torchrl_lpt.data import load_minari_dataset

        maze = load_minari_dataset(dataset_id, root).recover_environment(eval_env=True).unwrapped.maze
    return functools.partial(_minari_eval_env, dataset_id, root), maze


# ------------------------------------------------------------------------ 3. preset + target
def make_config(args, dataset_id: str, env_spec=None):
    """The LPT config (preset, profile, ``key=value``) and one config per asked baseline (``dt.key=value``, ...)."""
    from torchrl_lpt.config import apply_overrides
    from torchrl_lpt.presets import fit_horizon, get_preset, preset_for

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


def preset_reason(args, dataset_id: str, env_spec, cfg) -> str:
    """One line: which preset, why (the field of the dataset id or env id that matched) and how to choose another."""
    if args.preset:
        return f"preset {cfg.name}: given by --preset"
    from torchrl_lpt.presets import _ALIASES, _ENV_FAMILIES, env_spec_fields  # preset_for's own tables

    hits = [alias for alias in _ALIASES if alias in dataset_id.lower()]
    if hits:
        why = f"the dataset id {dataset_id!r} contains {max(hits, key=len)!r}"
    else:
        env_id, _ = env_spec_fields(env_spec)
        family = max((f for f in _ENV_FAMILIES if env_id and f in env_id.lower()), key=len)
        why = f"the dataset's env id {env_id!r} contains {family!r}"
    return f"preset {cfg.name}: picked because {why} (choose another with --preset NAME)"


def make_logger(kind: str, out: Path, name: str):
    if kind == "none":
        return None
    from torchrl.record.loggers import get_logger

    return get_logger(kind, logger_name=str(out), experiment_name=name)


# --------------------------------------------------------------------------- 4. one seed
def run_seed(seed, args, dataset, dataset_id, cfg, baseline_cfgs, target, make_env, out: Path, heldout=None,
             main_rank: bool = True) -> dict | None:
    """Train one seed (data-parallel under torchrun), then evaluate it on rank 0; other ranks return None."""
    from torchrl_lpt import plots
    from torchrl_lpt.checkpoint import atomic_save
    from torchrl_lpt.diagnostics import diagnose_run, explain, plan_use_sentence, unstable_guidance
    from torchrl_lpt.eval import evaluate
    from torchrl_lpt.factory import make_actor
    from torchrl_lpt.planning import PlanStart
    from torchrl_lpt.train import TrainingRun

    seed_dir = out / f"seed{seed}"
    ckpt = seed_dir / "checkpoint.pt"
    max_steps = cfg.max_episode_steps or 1000
    eval_kw = dict(episodes=args.eval_episodes, n_envs=args.n_envs, ref_scores=dataset.ref_scores,
                   max_steps=max_steps, parallel=args.parallel)

    def periodic_eval(step, loss, chains):
        # cfg.plan_init's start: the best chain, or the posteriors of the trajectories near the target
        start = PlanStart.from_config(cfg, chains, dataset.returns, loss=loss, dataset=dataset, targets=[target])
        actor = make_actor(loss, cfg, target_return=target, plan_start=start)
        metrics = evaluate(actor, make_env, seed=10_000 + seed, **eval_kw).summary()
        # the plan diagnostics as training goes (logged as diag/*): is the posterior collapsing?
        d = diagnose_run(loss, cfg, dataset, target_return=target, plan_start=start, heldout=heldout, seed=seed,
                         guidance_weights=(cfg.guidance_weight,), n_traj=32, n_top=8)[0]
        return metrics | {f"diag/{k}": v for k, v in d.to_dict().items() if k != "n_traj"}

    # Algorithm 1. TrainingRun builds the model, optimizer and replay buffer (with a chain per trajectory),
    # resumes a checkpoint, and around each step logs, evaluates (periodic_eval) and checkpoints; Ctrl-C or
    # SIGTERM stops after a whole step, saved. Under torchrun each rank samples its shard and mle_step all-reduces.
    steps = lpt_steps(args, cfg)
    run = TrainingRun(dataset, cfg, steps=args.steps, seed=seed, checkpoint=ckpt, resume=args.resume,
                      checkpoint_every=max(1, steps // 10), log_every=max(1, steps // 100),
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
    where = "held-out" if heldout is not None else "training"
    print(f"seed {seed}: plan diagnostics on {where} trajectories (a minute or so on a CPU) ...", flush=True)
    start = PlanStart.from_config(cfg, result.chains(), dataset.returns, loss=result.loss, dataset=dataset,
                                  targets=[target])
    # does the plan carry information? (posterior collapse check, torchrl_lpt.diagnostics; the CLI
    # `python -m torchrl_lpt.diagnostics CHECKPOINT` recomputes these very figures from the checkpoint)
    # (one set of posterior chains, one plan per guidance weight: LPT's and LPT-EI's)
    diagnostics = dict(zip(("LPT", "LPT-EI"), diagnose_run(result.loss, cfg, dataset, target_return=target,
                                                           plan_start=start, heldout=heldout, seed=seed,
                                                           progress=True)))
    print(f"seed {seed}, {where} trajectories: {plan_use_sentence(diagnostics['LPT'])}")
    if args.verbose:
        print(f"seed {seed} plan diagnostics ({where} trajectories, plans for y={target:g}, w={cfg.guidance_weight}):\n"
              + explain(diagnostics["LPT"]))
    warning = unstable_guidance(diagnostics["LPT"], diagnostics["LPT-EI"], float(dataset.returns.float().std()))
    if warning:
        print(f"warning: seed {seed}, LPT-EI: {warning}")
    scores, rollouts = {}, {}
    # LPT-EI only where its weight can act: w enters through the planning Langevin steps (LPTConfig.guidance_acts)
    planners = (("LPT", cfg.guidance_weight), ("LPT-EI", cfg.guidance_weight_ei))[:2 if cfg.guidance_acts else 1]
    for label, w in planners:
        actor = make_actor(result.loss, cfg, target_return=target, guidance_weight=w, plan_start=start)
        res = evaluate(actor, make_env, seed=seed, keep_rollouts=True, progress=True, **eval_kw)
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
        scores[label] = evaluate(policy, make_env, seed=seed, progress=True, **eval_kw)
        print(f"seed {seed} {label}: {scores[label].score_label} {scores[label].score:.1f} "
              f"[train {baseline_time[label]:.0f}s]")
    if not args.no_plots:
        plots.learning_curve(result.history, seed_dir / "learning_curve.png", title=f"{dataset_id} seed {seed}")
    return {"scores": scores, "rollouts": rollouts, "result": result, "train_time": train_time,
            "baseline_time": baseline_time,
            "diagnostics": diagnostics, "guidance_warning": warning}


def baseline_runs(baseline_cfgs: dict, dataset, rewards: str):
    """``(name, config, table label, data)`` per baseline run: a reward-based baseline (:data:`USES_REWARDS`)
    learns from the dense rewards, the delayed ones (``TrajectoryDataset.delayed_rewards``)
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
        scale = (f"Normalized score = 100 (R - ref_min) / (ref_max - ref_min): 0 is a random policy, 100 is "
                 f"{reference_policy(dataset)} (ref_min {refs[0]:.2f}, ref_max {refs[1]:.2f}: their mean returns on "
                 "the evaluation env, from the dataset's metadata).")
    return (scale + f" Budget: {meta['train_steps']} gradient steps, {meta.get('profile', '?')} profile; a small "
            "CPU budget gives small scores, so compare the methods within this table, not with the paper's.")


def reference_policy(dataset) -> str:
    """Who scores 100."""
    return ("the waypoint controller that generated the data" if dataset.metadata.get("generator") == "maze2d"
            else "the dataset's reference (expert) policy")


def budgets(per_seed: dict, meta: dict) -> str:
    """Each method's training budget and its measured wall time, for the table."""
    import numpy as np

    runs = list(per_seed.values())
    parts = [f"LPT {meta['train_steps']} x {meta['batch_size']} trajectories "
             f"({np.mean([r['train_time'] for r in runs]):.0f} s)"]
    for label, (steps, batch, unit) in meta.get("baseline_budgets", {}).items():
        times = [r["baseline_time"][label] for r in runs if label in r["baseline_time"]]
        parts.append(f"{label} {steps} x {batch} {unit} ({np.mean(times):.0f} s)" if times else f"{label} {steps}")
    return "; ".join(parts)


def aggregate(per_seed: dict) -> dict:
    """``{method: aggregate_seeds(...)}`` over the seeds run so far."""
    from torchrl_lpt.eval import aggregate_seeds

    return {m: aggregate_seeds([per_seed[s]["scores"][m] for s in per_seed])
            for m in next(iter(per_seed.values()))["scores"]}


def write_table(out: Path, dataset, dataset_id, cfg, target, per_seed: dict, meta: dict) -> str:
    import numpy as np

    agg = aggregate(per_seed)
    label = next(iter(agg.values()))["score_label"]

    def spread(a, key, fmt):  # one seed has no spread: "n/a", not a measured 0
        return f"{fmt(a[key + '_mean'])} ± " + (fmt(a[key + "_std"]) if a["n_seeds"] > 1 else "n/a")

    lines = [f"## {dataset_id}: {label}, mean ± std over seeds {list(per_seed)}", "", score_meaning(dataset, meta), "",
             f"n_traj={len(dataset)}, steps={int(dataset.lengths.sum())}, target y={target:g}, "
             f"{meta['episodes']} episodes per seed, {meta['train_steps']} gradient steps", "",
             "Budgets (gradient steps x batch; mean training wall time per seed): " + budgets(per_seed, meta), "",
             f"Planner: {cfg.planner}.", "",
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
              f"their own: {np.mean([d.posterior_gain_top for d in gains]):+.4f}; torchrl_lpt.diagnostics, "
              "docs/model.md)"]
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


def plain_summary(dataset, per_seed: dict, meta: dict) -> str:
    """The run in plain words, one sentence each: the score against what 0 and 100 mean, the success
    rate, whether the plan is used, and how LPT compares with the baselines of the table."""
    import numpy as np

    from torchrl_lpt.diagnostics import PLAN_USED_NATS

    agg = aggregate(per_seed)
    lpt, seeds = agg["LPT"], len(per_seed)
    over = f"the mean over {seeds} seeds" if seeds > 1 else "one seed"
    if dataset.ref_scores is None:
        score = (f"- Score: LPT's mean return is {lpt['return_mean']:.1f} ({over}); the dataset has no reference "
                 "scores, so there is no 0-100 scale.")
    else:
        score = (f"- Score: LPT scores {lpt['score_mean']:.1f} ({over}) on a scale where 0 is a random policy and "
                 f"100 is {reference_policy(dataset)}. With {meta['train_steps']} gradient steps ({meta['profile']} "
                 "profile) scores near 0 are usual; compare methods within this run (docs/results.md lists what we "
                 "measured).")
    lines = ["What this run found:", score]
    if "success_mean" in lpt:
        lines.append(f"- Success: LPT reaches the goal in {lpt['success_mean']:.0%} of its "
                     f"{meta['episodes'] * seeds} evaluation episodes.")
    gain = float(np.mean([v["diagnostics"]["LPT"].info_gain for v in per_seed.values()]))
    if gain >= PLAN_USED_NATS:
        lines.append(f"- Plan: the generator uses its plan z (a trajectory's own plan predicts its actions better "
                     f"than a random one, by {gain:+.2f} nats per step; 0 would mean it is ignored).")
    else:
        lines.append(f"- Plan: the generator ignores its plan z ({gain:+.3f} nats per step, below {PLAN_USED_NATS}): "
                     "planning for a return changes nothing and LPT acts like behaviour cloning.")
    others = [m for m in agg if m not in ("LPT", "LPT-EI")]
    key = "score_mean" if dataset.ref_scores is not None else "return_mean"
    if others:
        best = max(agg, key=lambda m: agg[m][key])
        lpt = "LPT-EI" if "LPT-EI" in agg else "LPT"
        lines.append(f"- Against the baselines: the best in this table is {best} ({agg[best][key]:.1f}); {lpt} "
                     f"{agg[lpt][key]:.1f}, " + ", ".join(f"{m} {agg[m][key]:.1f}" for m in others) + ".")
    lines.append("Details: results.md and results.json (every diagnostic); --verbose prints them explained.")
    return "\n".join(lines)


def figures(out: Path, dataset, maze, run: dict, target: float, n: int = 10) -> None:
    import torch
    from tqdm.auto import tqdm

    from torchrl_lpt import plots
    from torchrl_lpt.data import CropToLongest

    result = run["result"]
    roll = run["rollouts"]["LPT"][0]
    if maze is not None:
        order = torch.argsort(dataset.returns, descending=True)[: n // 2].tolist()
        order += torch.randperm(len(dataset))[: n - len(order)].tolist()
        train_xy = [dataset.data["observation"][i, : int(dataset.lengths[i]), :2].numpy() for i in order]
        done = roll["next", "done"].squeeze(-1)
        xy = []
        for e in range(min(n, roll.shape[0])):
            stop = int(done[e].nonzero()[0]) + 1 if done[e].any() else done.shape[1]
            xy.append(roll["observation"][e, :stop, :2].numpy())
        plots.maze_trajectories(maze, train_xy, xy, out / "maze_trajectories.png",
                                titles=(f"training data: the {n // 2} best and {n - n // 2} random trajectories",
                                        f"LPT, planned for y = {target:g}"))
    idx = torch.randperm(len(dataset))[:200]
    loss = result.loss
    chunks = [CropToLongest()(dataset.data[rows]) for rows in idx.split(25)]  # step keys cut to each chunk's longest
    z0_train = torch.cat([plots.posterior_z0(loss, batch) for batch in tqdm(
        chunks, desc="t-SNE: posteriors of training trajectories", leave=False)])
    z0_plan = roll["next", "lpt_z0"][:, 0]
    with torch.no_grad():
        z_train, z_plan = loss.latent(z0_train), loss.latent(z0_plan)
    plots.latent_tsne(z0_train, z0_plan, z_train, z_plan, out / "latent_tsne.png",
                      train_returns=torch.cat([b["return"] for b in chunks]).numpy())


def main(argv=None) -> dict | None:
    args = parse_args(argv)  # standard library only up to here: --help answers at once
    if args.list_overrides:
        print(list_overrides(args))
        return None
    import torch

    from torchrl_lpt.distributed import setup as setup_distributed
    from torchrl_lpt.planning import resolve_target

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    check_inputs(args)  # before any work: a bad argument must not cost a dataset or a training run
    ddp = setup_distributed(args.device)  # None unless launched by torchrun with several ranks
    main_rank = ddp is None or ddp.is_main

    def read_data():
        dataset, dataset_id = load_dataset(args)  # generates the data on first use
        heldout = None
        if args.heldout_fraction > 0:
            dataset, heldout = dataset.split(args.heldout_fraction, seed=0)
        env_spec = dataset.metadata.get("eval_env_spec") or dataset.metadata.get("env_spec")
        cfg, baseline_cfgs = make_config(args, dataset_id, env_spec)
        if args.rewards != "dense":
            dataset.delayed_rewards()  # no step rewards in the data: a clear error now, not after training LPT
        target = resolve_target(args.target_return, cfg, {"return_max": float(dataset.returns.max())},
                                dataset.ref_scores)
        check_target(target, dataset, cfg, dataset_id)  # the last input check: it needs the data's returns
        return dataset, dataset_id, heldout, env_spec, cfg, baseline_cfgs, target

    def prepare():
        read_data()  # rank 0 generates the data and checks the target before the folder is touched
        prepare_run_folder(out, args)

    t_start = time.perf_counter()  # the one wall clock: printed at the end and stored as wall_time_s
    if ddp is not None:  # rank 0 alone touches the folder and the data; its error stops every rank
        ddp.broadcast_from_main(prepare)
        dataset, dataset_id, heldout, env_spec, cfg, baseline_cfgs, target = read_data()
    else:
        dataset, dataset_id, heldout, env_spec, cfg, baseline_cfgs, target = read_data()
        prepare_run_folder(out, args)
    make_env, maze = env_factory(dataset, dataset_id, args.root)
    if main_rank:
        print(f"{dataset!r}\n{preset_reason(args, dataset_id, env_spec, cfg)}\n"
              f"preset {cfg.name} ({args.profile}): K={cfg.context_length} layers={cfg.n_layers} "
              f"hidden={cfg.hidden} latent={cfg.latent_shape} batch={cfg.batch_size}"
              + (f" ({ddp.world_size} ranks of {cfg.batch_size // ddp.world_size})" if ddp else "")
              + f"; target y={target:g}; ref scores {dataset.ref_scores or 'none (raw returns)'}", flush=True)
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
              "latents (the posteriors need Langevin runs: a minute or two on a CPU; --no-plots skips this) ...",
              flush=True)
        t_fig = time.perf_counter()
        figures(out, dataset, maze, per_seed[args.seeds[0]], target)
        meta["figures_time_s"] = time.perf_counter() - t_fig
        print(f"figures done in {meta['figures_time_s']:.0f}s")
    meta["wall_time_s"] = time.perf_counter() - t_start
    table = write_table(out, dataset, dataset_id, cfg, target, per_seed, meta)  # wall_time_s: the whole run
    summary = plain_summary(dataset, per_seed, meta)
    print("\n" + table + f"\n\nwall time {meta['wall_time_s']:.0f}s (data to figures; results.json "
          f"wall_time_s); written to {out}/results.md, results.json" + ("" if args.no_plots else ", *.png")
          + "\n\n" + summary)
    return {"table": table, "out": out, "per_seed": per_seed, "summary": summary}


def lpt_steps(args, cfg) -> int:
    """LPT's gradient steps: ``--steps``, else the config's (``--steps 0`` is a baseline-only run, LPT untrained)."""
    return cfg.train_steps if args.steps is None else args.steps


def resume_command(argv) -> str:
    """The command line that continues an interrupted run: the same arguments, with --resume (under torchrun:
    torchrun with this node's process count; a multi-node run adds its own rendezvous options)."""
    from torchrl_lpt.distributed import launched_by_torchrun

    script = os.path.relpath(__file__)
    args = ["--resume"] + [a for a in argv if a not in ("--resume", "--force")]
    launcher = ["python"]
    if launched_by_torchrun():
        launcher = ["torchrun", "--nproc_per_node", os.environ.get("LOCAL_WORLD_SIZE", os.environ["WORLD_SIZE"])]
    return shlex.join([*launcher, script if not script.startswith("..") else __file__, *args])


def cli(argv=None) -> int:
    """``main`` for a terminal: bad input is one ``error:`` line (exit 2); Ctrl-C (exit 130) and SIGTERM
    (``kill PID``, exit 143) save a checkpoint during training and say how to resume."""
    argv = sys.argv[1:] if argv is None else list(argv)
    previous = None
    try:
        parse_args(argv)  # --help and argparse's errors first, before anything is imported
        from torchrl_lpt.train import raise_on_sigterm

        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # SIGTERM outside training: exit 143, said so
            previous = signal.signal(signal.SIGTERM, raise_on_sigterm)
        main(argv)
    except KeyboardInterrupt as err:
        signum = getattr(err, "signum", signal.SIGINT)
        if int(os.environ.get("RANK", "0")) == 0:  # under torchrun every rank stops; one says how to go on
            what = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
            print(f"\n{what}{f' ({err})' if str(err) else ''}. Continue with:\n  {resume_command(argv)}",
                  file=sys.stderr)
        return 128 + signum
    except (KeyError, ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"error: {err.args[0] if err.args else err}", file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if "torch" in sys.modules:
            import torch

            if torch.distributed.is_available() and torch.distributed.is_initialized():
                torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(cli())
