"""How the plan and the score move with the target return y and the guidance weight w.

    python experiments/target_sweep.py RUN/seed0/checkpoint.pt [--root DIR] [--targets 0 q0.9 data_max ref_max env_target]
    python experiments/target_sweep.py RUN/seed0/checkpoint.pt --policy dt [--dt-file RUN/seed0/dt.pt] [--targets ...]
    python experiments/target_sweep.py RUN/seed0/checkpoint.pt plan_init=posteriors plan_bank_k=64 plan_bank_start_k=8 \
        plan_langevin_steps=0      # key=value: how LPT plans (torchrl_lpt.config.PLANNING_FIELDS), as the example

For one trained model (a checkpoint of ``examples/lpt_d4rl.py``) and each ``(y, w)``: the
plans' predicted return ``r(U(z))`` and ``||z0||`` (64 plans, against the training
posteriors' norm, from the stored chains), and the normalised score of the actor.
``qF`` is the F-quantile of the training returns.

``--policy dt`` plays the run's saved DT baseline (``dt.pt`` beside the checkpoint, written by
``--baseline dt``) with its return token set to each ``y`` instead: the same targets, env and
episode starts, so ``experiments/sweep_contrast.py`` can ask of DT what it asks of LPT
(does the behaviour follow y?). DT has no guidance weight (rows carry ``w: null``).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import torch

from torchrl_lpt.baselines.dt import load_dt
from torchrl_lpt.checkpoint import load_checkpoint
from torchrl_lpt.config import PLANNING_FIELDS, apply_planning_overrides
from torchrl_lpt.data import TrajectoryDataset
from torchrl_lpt.eval import evaluate
from torchrl_lpt.factory import make_actor, training_split
from torchrl_lpt.planning import PlanStart, resolve_target


def example_env_factory():
    """``env_factory(dataset, dataset_id, root)`` of examples/lpt_d4rl.py: the env the example evaluates on."""
    spec = importlib.util.spec_from_file_location("lpt_d4rl", Path(__file__).parents[1] / "examples" / "lpt_d4rl.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.env_factory


def take_back_overrides(args, *flags: str) -> None:
    """Give the ``key=value`` items that a multi-value flag swallowed (``--targets 0 data_max plan_init=chain``)
    back to ``args.overrides``: no target nor weight has an ``=``."""
    for flag in flags:
        values = getattr(args, flag)
        if values:
            args.overrides += [v for v in values if isinstance(v, str) and "=" in v]
            setattr(args, flag, [v for v in values if not (isinstance(v, str) and "=" in v)])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--root", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--targets", nargs="+", default=["0", "q0.9", "data_max", "ref_max", "env_target"])
    p.add_argument("--weights", nargs="+", default=None, help="LPT's guidance weights (default 1 3)")
    p.add_argument("--policy", choices=["lpt", "dt"], default="lpt",
                   help="lpt: the checkpoint's actor; dt: the run's saved DT baseline with its token at y")
    p.add_argument("--dt-file", default=None, help="--policy dt: the DT file (default dt.pt beside the checkpoint)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="how LPT plans, as the example and the diagnostics take it (default: the run's config): "
                        f"{', '.join(PLANNING_FIELDS)}")
    args = p.parse_intermixed_args(argv)
    take_back_overrides(args, "targets", "weights")
    try:
        args.weights = None if args.weights is None else [float(w) for w in args.weights]
    except ValueError:
        p.error(f"--weights must be numbers, got {args.weights}")
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if not Path(args.checkpoint).is_file():
        p.error(f"no such checkpoint: {args.checkpoint}")
    dt = None
    if args.policy == "dt":
        if args.weights is not None:
            p.error("--weights are LPT's guidance weights; --policy dt has none")
        dt_file = Path(args.dt_file) if args.dt_file else Path(args.checkpoint).parent / "dt.pt"
        try:
            dt = load_dt(dt_file)
        except (FileNotFoundError, ValueError) as e:
            p.error(f"{e} (train one with examples/lpt_d4rl.py --baseline dt, or pass --dt-file)")
        if args.overrides:
            p.error(f"{' '.join(args.overrides)} set how LPT plans; --policy dt plans nothing")
    elif args.dt_file:
        p.error("--dt-file needs --policy dt")
    weights = [None] if dt is not None else (args.weights or [1.0, 3.0])
    torch.set_num_threads(1)
    loss, cfg, state = load_checkpoint(args.checkpoint)
    loss.eval()
    try:
        cfg = apply_planning_overrides(cfg, args.overrides)
    except (KeyError, ValueError) as e:
        p.error(e.args[0] if e.args else str(e))
    full = TrajectoryDataset.from_minari(state["spec"]["source"], root=args.root)
    train, _ = training_split(full, int(state["spec"]["n_traj"]), repr(state["spec"]["source"]))
    post_norm = float(state["chains"]["z0_chain"][state["chains"]["z0_chain_valid"]].flatten(1).norm(dim=1).mean())
    make_env, _ = example_env_factory()(train, state["spec"]["source"], args.root)
    rows = []
    if dt is not None:
        print(f"DT baseline ({dt.cfg.conditioning} conditioning, {dt.cfg.train_steps} steps) with its token at each y; "
              f"data returns max {float(train.returns.max()):g}")
    else:
        print(f"training posteriors ||z0|| {post_norm:.2f}; data returns max {float(train.returns.max()):g}; planning: "
              f"{cfg.plan_langevin_steps} Langevin steps of {cfg.plan_step_size:g}")
    print("| y | w | r(U(z)) | ||z0|| | score | return | success |\n| --- | --- | --- | --- | --- | --- | --- |")
    targets = []  # every target resolved before any episode is played: a bad one costs nothing
    for t in args.targets:
        try:
            if t.startswith("q"):
                q = float(t[1:])
                if not 0 <= q <= 1:
                    raise ValueError(f"a quantile target qF needs F in [0, 1], got {t!r}")
                y = float(torch.quantile(train.returns.float(), q))
            else:
                y = resolve_target(t, cfg, {"return_max": float(train.returns.max())}, train.ref_scores)
        except ValueError as e:
            p.error(f"--targets {t}: {e}")
        targets.append((t, y))
    for t, y in targets:
        for w in weights:
            if dt is not None:  # the DT baseline's token at y: nothing is planned
                actor, pred, z0_norm = dt.policy(y), None, None
            else:
                # the run's planner (cfg.plan_init): the best chain, or the posteriors near this target
                start = PlanStart.from_config(cfg, state["chains"], train.returns, loss=loss, dataset=train,
                                              targets=[y])
                actor = make_actor(loss, cfg, target_return=y, guidance_weight=w, plan_start=start)
                torch.manual_seed(0)
                # near-start draws need a start: the bank's own trajectories' (the episodes' come from the env)
                bank_obs = None if start.bank is None else start.bank.first_obs
                first = None if bank_obs is None else bank_obs[torch.randint(len(bank_obs), (64,))]
                z0, z = actor.plan(64, observation=first)
                with torch.no_grad():
                    pred = float(loss.predict_return(z).mean())  # r(U(z)), data units
                z0_norm = float(z0.flatten(1).norm(dim=1).mean())
            r = evaluate(actor, make_env, episodes=args.episodes, n_envs=args.episodes, seed=0,
                         ref_scores=train.ref_scores, max_steps=cfg.max_episode_steps, parallel=False)
            row = {"target": t, "y": y, "w": w, "plan_return_pred": pred,
                   "plan_z0_norm": z0_norm, "score": r.score,
                   "return_mean": float(r.returns.mean()), "returns": r.returns.tolist(),
                   "success": None if r.success is None else float(r.success.mean()),
                   "successes": None if r.success is None else r.success.astype(bool).tolist()}
            rows.append(row)
            success = "-" if row["success"] is None else f"{row['success']:.0%}"
            plan = "- | - | -" if dt is not None else f"{w:g} | {pred:.3g} | {z0_norm:.2f}"
            print(f"| {t} ({y:.3g}) | {plan} | {r.score:.1f} | {row['return_mean']:.1f} | {success} |", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"policy": args.policy, "posterior_z0_norm": post_norm, "plan_step_size": cfg.plan_step_size,
                       "plan_langevin_steps": cfg.plan_langevin_steps, "plan_init": cfg.plan_init,
                       "plan_bank": cfg.plan_bank, "plan_bank_k": cfg.plan_bank_k,
                       "plan_bank_start_k": cfg.plan_bank_start_k, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
