"""Plans taken from the posteriors of the training trajectories whose returns are nearest the target.

    python experiments/posterior_plans.py RUN/seed0/checkpoint.pt [--root DIR] [--targets 0 data_max] [--k 16]
        [--bank fresh|chains] [--plan-steps 0] [--near-start N] [--episodes 100] [--out rows.json]

Not the paper's planner: the product's ``plan_init="posteriors"``, with its bank of fresh
posteriors (``plan_bank="fresh"``, ``--bank fresh``) or of the stored training chains
(``--bank chains``). LPT plans ``z0 ~ p(z0) p(y | z)^w`` by Langevin (``experiments/target_sweep.py``
plays that). Under the model, ``p(z | y)`` is also ``∫ p(z | tau, y) p(tau | y) dtau``. This script
estimates that integral from the data. For each target ``y`` it takes the ``--k`` training
trajectories whose returns are nearest ``y``. It infers a fresh posterior ``z0 ~ p(z0 | tau, y_tau)``
for each, with the final model (30 Langevin steps from noise, as the diagnostics do). Each episode
then plays one of them, drawn at random, with no planning steps. ``--bank chains`` takes the k
trajectories' persistent training chains instead (no inference: ``plan_bank="chains"``).
``--plan-steps N`` runs N steps of the paper's Langevin (``w = 1``, the checkpoint's step size) from
the draw. ``--near-start N`` also conditions on the episode's start, a Monte-Carlo ``p(z | y, s_0)``:
each episode draws among the N of the k trajectories whose first observation is nearest its own
(the product's ``plan_bank_start_k=N``: distance in the generator's normalised observations; until
2026-12-21 this probe measured it on the raw x-y position alone, experiments/LOG.md).
The rows have ``target_sweep.py``'s format (``w: null``), with the same episode starts
(``evaluate(seed=0)``), so ``experiments/sweep_contrast.py`` compares the targets. A row of this
script against the same target's row of ``target_sweep.py`` compares the two planners on the same
starts.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from target_sweep import example_env_factory  # noqa: E402  (the example's env, as target_sweep plays it)

from torchrl_lpt.actor import LPTActor  # noqa: E402
from torchrl_lpt.checkpoint import load_checkpoint  # noqa: E402
from torchrl_lpt.data import TrajectoryDataset  # noqa: E402
from torchrl_lpt.eval import evaluate  # noqa: E402
from torchrl_lpt.factory import training_split  # noqa: E402
from torchrl_lpt.planning import PlanBank, nearest_return_rows, resolve_target  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--root", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--targets", nargs="+", default=["0", "data_max"])
    p.add_argument("--k", type=int, default=16, help="training trajectories per target (nearest returns)")
    p.add_argument("--bank", choices=("fresh", "chains"), default="fresh",
                   help="fresh posteriors of the k trajectories (30 steps from noise), or their stored training chains")
    p.add_argument("--plan-steps", type=int, default=0, help="Langevin steps of the paper's planner from the draw")
    p.add_argument("--near-start", type=int, default=None,
                   help="draw among the N of the k whose start is nearest the episode's (with --bank fresh, 0 steps)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    if args.k < 1:
        p.error(f"--k must be >= 1, got {args.k}")
    if args.plan_steps < 0:
        p.error(f"--plan-steps must be >= 0, got {args.plan_steps}")
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.near_start is not None and (args.near_start < 1 or args.bank != "fresh" or args.plan_steps):
        p.error(f"--near-start must be >= 1, with --bank fresh and --plan-steps 0; got {args.near_start}, "
                f"--bank {args.bank}, --plan-steps {args.plan_steps}")
    if not Path(args.checkpoint).is_file():
        p.error(f"no such checkpoint: {args.checkpoint}")
    torch.set_num_threads(1)
    loss, cfg, state = load_checkpoint(args.checkpoint)
    loss.eval()
    full = TrajectoryDataset.from_minari(state["spec"]["source"], root=args.root)
    train, _ = training_split(full, int(state["spec"]["n_traj"]), repr(state["spec"]["source"]))
    if args.k > len(train):
        p.error(f"--k {args.k} is more than the {len(train)} training trajectories")
    targets = []  # every target resolved before any episode is played
    for t in args.targets:
        try:
            targets.append((t, resolve_target(t, cfg, {"return_max": float(train.returns.max())}, train.ref_scores)))
        except ValueError as e:
            p.error(f"--targets {t}: {e}")
    stored = PlanBank.from_chains(state["chains"], train.returns)
    if args.bank == "chains" and stored is None:
        p.error("--bank chains: the checkpoint stores no training chain")
    make_env, _ = example_env_factory()(train, state["spec"]["source"], args.root)
    print(f"plans: {'fresh posteriors' if args.bank == 'fresh' else 'stored chains'} of the {args.k} training "
          f"trajectories nearest each target, one per episode, then {args.plan_steps} Langevin steps")
    print("| y | returns of the k | r(U(z)) | score | return | success |\n| --- | --- | --- | --- | --- | --- |")
    rows = []
    for t, y in targets:
        if args.bank == "fresh":
            bank = PlanBank.infer(loss, train, y, args.k, starts=args.near_start is not None)
        else:
            bank = stored.rows(nearest_return_rows(stored.returns, [y], args.k))
        returns = bank.returns
        # the product's actor: each plan starts from one of the bank's k rows nearest y (here: all of them); with
        # --near-start, the product's start-conditioned draw (the bank keeps its trajectories' first observations)
        actor = LPTActor(loss.prior, loss.trajectory_generator, loss.return_head, target_return=y,
                         plan_init="posteriors", plan_bank=bank, plan_bank_k=args.k,
                         plan_bank_start_k=args.near_start or 0, langevin_steps=args.plan_steps,
                         langevin_step_size=cfg.plan_step_size).eval()
        with torch.no_grad():  # r(U(z)) of the whole bank (drawing from it here would shift the episodes' draws)
            pred = float(loss.predict_return(actor.latent(bank.z0)).mean())
        torch.manual_seed(0)  # the draws and the Langevin noise
        r = evaluate(actor, make_env, episodes=args.episodes, n_envs=args.episodes, seed=0,
                     ref_scores=train.ref_scores, max_steps=cfg.max_episode_steps, parallel=False)
        row = {"target": t, "y": y, "w": None, "k": args.k, "bank": args.bank, "plan_steps": args.plan_steps,
               "near_start": args.near_start,
               "bank_returns": returns.tolist(),
               "plan_return_pred": pred, "score": r.score, "return_mean": float(r.returns.mean()),
               "returns": r.returns.tolist(), "success": None if r.success is None else float(r.success.mean()),
               "successes": None if r.success is None else r.success.astype(bool).tolist()}
        rows.append(row)
        success = "-" if row["success"] is None else f"{row['success']:.0%}"
        print(f"| {t} ({y:.3g}) | {returns.min():.3g}-{returns.max():.3g} | {pred:.3g} | {r.score:.1f} | "
              f"{row['return_mean']:.1f} | {success} |", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"policy": "lpt-posteriors", "k": args.k, "bank": args.bank, "plan_steps": args.plan_steps,
                       "near_start": args.near_start, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
