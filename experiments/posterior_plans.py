"""Plans taken from the posteriors of the training trajectories whose returns are nearest the target.

    python experiments/posterior_plans.py RUN/seed0/checkpoint.pt [--root DIR] [--targets 0 data_max]
        [--episodes 100] [--out rows.json] [plan_bank_k=16] [plan_bank=fresh|chains] [plan_langevin_steps=0]
        [plan_bank_start_k=N]

Not the paper's planner: the product's experimental ``plan_init="posteriors"``, with its bank of fresh
posteriors (``plan_bank=fresh``) or of the stored training chains (``plan_bank=chains``); the ``key=value``
overrides are the example's (one parser, ``torchrl_lpt.config.apply_planning_overrides``). LPT plans
``z0 ~ p(z0) p(y | z)^w`` by Langevin (``experiments/target_sweep.py`` plays that). Under the model,
``p(z | y)`` is also ``∫ p(z | tau, y) p(tau | y) dtau``. This script estimates that integral from the data.
For each target ``y`` it takes the ``plan_bank_k`` training trajectories whose returns are nearest ``y``. It
infers a fresh posterior ``z0 ~ p(z0 | tau, y_tau)`` for each, with the final model (30 Langevin steps from
noise, as the diagnostics do). Each episode then plays one of them, drawn at random, with no planning steps.
``plan_bank=chains`` takes the k trajectories' persistent training chains instead (no inference).
``plan_langevin_steps=N`` runs N steps of the paper's Langevin (``w = 1``, the checkpoint's step size) from
the draw. ``plan_bank_start_k=N`` also conditions on the episode's start, a Monte-Carlo ``p(z | y, s_0)``:
each episode draws among the N of the k trajectories whose first observation is nearest its own (distance
in the generator's normalised observations; until 2026-12-21 this probe measured it on the raw x-y
position alone, experiments/LOG.md).
The rows have ``target_sweep.py``'s format (``w: null``), with the same episode starts
(``evaluate(seed=0)``), so ``experiments/sweep_contrast.py`` compares the targets. A row of this
script against the same target's row of ``target_sweep.py`` compares the two planners on the same
starts. ``target_sweep.py CKPT plan_init=posteriors plan_langevin_steps=0`` plays the same draw through the
product's ``plan_starts`` / ``make_actor``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from target_sweep import example_env_factory, take_back_overrides  # noqa: E402  (as target_sweep plays it)

from torchrl_lpt.config import LPTConfig, apply_planning_overrides, parse_overrides  # noqa: E402

from torchrl_lpt.actor import LPTActor  # noqa: E402
from torchrl_lpt.checkpoint import load_checkpoint  # noqa: E402
from torchrl_lpt.data import TrajectoryDataset  # noqa: E402
from torchrl_lpt.eval import evaluate  # noqa: E402
from torchrl_lpt.factory import training_split  # noqa: E402
from torchrl_lpt.planning import PlanBank, nearest_return_rows, resolve_target  # noqa: E402


# What this study plays unless the command line says otherwise: a draw with no Langevin step.
STUDY = {"plan_init": "posteriors", "plan_bank_k": 16, "plan_bank": "fresh", "plan_langevin_steps": 0,
         "plan_bank_start_k": 0}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--root", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--targets", nargs="+", default=["0", "data_max"])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="the draw, as the example and the diagnostics take it: plan_bank_k (default 16), plan_bank "
                        "(fresh|chains, default fresh), plan_langevin_steps (default 0), plan_bank_start_k (default 0: "
                        "the return alone; N >= 1 with plan_bank=fresh and 0 steps)")
    args = p.parse_intermixed_args(argv)
    take_back_overrides(args, "targets")
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if not Path(args.checkpoint).is_file():
        p.error(f"no such checkpoint: {args.checkpoint}")
    torch.set_num_threads(1)
    loss, cfg, state = load_checkpoint(args.checkpoint)
    loss.eval()
    try:  # this study's draw: plan_init=posteriors with the defaults above, then the command line's key=value
        cfg = apply_planning_overrides(cfg, dict(STUDY, **parse_overrides(LPTConfig, args.overrides)))
    except (KeyError, ValueError) as e:
        p.error(e.args[0] if e.args else str(e))
    k, bank_kind, steps = cfg.plan_bank_k, cfg.plan_bank, cfg.plan_langevin_steps
    near_start = cfg.plan_bank_start_k or None
    if near_start is not None and (bank_kind != "fresh" or steps):
        p.error(f"plan_bank_start_k={near_start} needs plan_bank=fresh and plan_langevin_steps=0; got "
                f"plan_bank={bank_kind}, plan_langevin_steps={steps}")
    full = TrajectoryDataset.from_minari(state["spec"]["source"], root=args.root)
    train, _ = training_split(full, int(state["spec"]["n_traj"]), repr(state["spec"]["source"]))
    if k > len(train):
        p.error(f"plan_bank_k={k} is more than the {len(train)} training trajectories")
    targets = []  # every target resolved before any episode is played
    for t in args.targets:
        try:
            targets.append((t, resolve_target(t, cfg, {"return_max": float(train.returns.max())}, train.ref_scores)))
        except ValueError as e:
            p.error(f"--targets {t}: {e}")
    stored = PlanBank.from_chains(state["chains"], train.returns)
    if bank_kind == "chains" and stored is None:
        p.error("plan_bank=chains: the checkpoint stores no training chain")
    make_env, _ = example_env_factory()(train, state["spec"]["source"], args.root)
    print(f"plans: {'fresh posteriors' if bank_kind == 'fresh' else 'stored chains'} of the {k} training "
          f"trajectories nearest each target, one per episode, then {steps} Langevin steps")
    print("| y | returns of the k | r(U(z)) | score | return | success |\n| --- | --- | --- | --- | --- | --- |")
    rows = []
    for t, y in targets:
        if bank_kind == "fresh":
            bank = PlanBank.infer(loss, train, y, k, starts=near_start is not None)
        else:
            bank = stored.rows(nearest_return_rows(stored.returns, [y], k))
        returns = bank.returns
        # the product's actor: each plan starts from one of the bank's k rows nearest y (here: all of them); with
        # plan_bank_start_k, the product's start-conditioned draw (the bank keeps its trajectories' first observations)
        actor = LPTActor(loss.prior, loss.trajectory_generator, loss.return_head, target_return=y,
                         plan_init="posteriors", plan_bank=bank, plan_bank_k=k, plan_bank_start_k=near_start or 0,
                         langevin_steps=steps, langevin_step_size=cfg.plan_step_size).eval()
        with torch.no_grad():  # r(U(z)) of the whole bank (drawing from it here would shift the episodes' draws)
            pred = float(loss.predict_return(actor.latent(bank.z0)).mean())
        torch.manual_seed(0)  # the draws and the Langevin noise
        r = evaluate(actor, make_env, episodes=args.episodes, n_envs=args.episodes, seed=0,
                     ref_scores=train.ref_scores, max_steps=cfg.max_episode_steps, parallel=False)
        row = {"target": t, "y": y, "w": None, "k": k, "bank": bank_kind, "plan_steps": steps,
               "near_start": near_start,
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
            json.dump({"policy": "lpt-posteriors", "k": k, "bank": bank_kind, "plan_steps": steps,
                       "near_start": near_start, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
