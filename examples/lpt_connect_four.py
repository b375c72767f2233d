"""Latent Plan Transformer on Connect Four (paper Sec. 4.4): data -> train -> play vs ESPER's opponent -> table.

    python examples/lpt_connect_four.py                     # 20k-step data, CPU-sized LPT + DT, 500 games x 3 seeds
    python examples/lpt_connect_four.py --steps 50000 --train-steps 400 --seeds 0
    python examples/lpt_connect_four.py --profile paper train_steps=20000   # the paper's sizes (needs a GPU)

Configuration: flags for the run (below), then ``key=value`` overrides of the
``connect-four`` preset's :class:`~torchrl_lpt.config.LPTConfig` (``hidden=64 lr=3e-4``)
and ``dt.key=value`` overrides of the DT baseline's :class:`~torchrl_lpt.baselines.dt.DTConfig`.
``--profile small`` (default) shrinks the preset so that it trains on a CPU
(:data:`SMALL`); ``--profile paper`` keeps the appendix table (3 layers, 4 heads,
hidden 128, K=4, lr 1e-3).

Steps: (1) generate the ``torchrl_lpt/connect-four-v0`` dataset (or reuse the one in
``--root``: a stored dataset is reused as is, whatever its size; ``--force`` regenerates),
(2) per seed, train discrete LPT (illegal columns masked by ``action_mask`` at play time),
and the Decision Transformer baseline on the same data (final-return specification,
same sizes, learning rate, context and number of gradient steps as LPT), (3) play
``--games`` games against the stochastic ESPER opponent with
:func:`~torchrl_lpt.envs.connect_four.policies.play_games`: LPT planned for the target
return ``y`` (default 1, a win) and, with the same model, for each ``--sweep-targets``
value (default -1 and 0: does the score follow the plan's target?), DT conditioned on the
same ``y`` (its most likely legal column, and its column sampled from the softmax), and
the two behaviour policies of the data (specialised, epsilon-greedy optimal), (4) print
and write ``results.md`` / ``results.json``: mean return and win / draw / loss rates,
mean ± std over seeds.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_lpt.checkpoint import atomic_save
from torchrl_lpt.config import apply_overrides
from torchrl_lpt.data import TrajectoryDataset
from torchrl_lpt.envs.connect_four import ConnectFourEnv
from torchrl_lpt.envs.connect_four.policies import OptimalPolicy, SpecialisedPolicy, play_games
from torchrl_lpt.factory import make_actor
from torchrl_lpt.generators import connect_four as c4_data
from torchrl_lpt.planning import PlanStart
from torchrl_lpt.presets import get_preset
from torchrl_lpt.train import train

# CPU-sized overrides of the preset (--profile small). The preset's return_sigma is 0.1 (presets.RETURN_SIGMA):
# with a sigma of 1 the return term is too weak at a CPU budget, the return head does not learn and the plans
# ignore y (docs/connect_four.md has the measurement).
SMALL = dict(hidden=64, n_heads=4, latent_dim=16, batch_size=32, langevin_steps=4, train_steps=1000)
# DT on the same footing: LPT's generator sizes, context, learning rate; ~as many action
# predictions per batch (128 windows of K=4 steps vs 32 games of ~11 steps).
DT_BASE = dict(n_layers=3, n_heads=4, dropout=0.1, batch_size=128, weight_decay=1e-4, warmup_ratio=0.1)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--steps", type=int, default=20_000, help="agent transitions of a generated dataset")
    p.add_argument("--root", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the generated dataset")
    p.add_argument("--force", action="store_true", help="regenerate the dataset even if one is stored")
    p.add_argument("--workers", type=int, default=2, help="processes generating the dataset")
    p.add_argument("--profile", choices=("small", "paper"), default="small")
    p.add_argument("--train-steps", type=int, default=None, help="gradient steps (default: the config's)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--games", type=int, default=500, help="games per method and seed")
    p.add_argument("--n-envs", type=int, default=64, help="boards played together")
    p.add_argument("--target-return", type=float, default=None, help="LPT's planning target y (default: preset, 1)")
    p.add_argument("--sweep-targets", type=float, nargs="*", default=[-1.0, 0.0],
                   help="LPT also plays planned for each of these targets, same model (rows 'LPT (y=...)'; "
                        "does the score follow y?); none: --sweep-targets with no value")
    p.add_argument("--epsilon", type=float, default=c4_data.EPSILON, help="epsilon of the optimal behaviour policy")
    p.add_argument("--no-behaviour", action="store_true", help="do not score the behaviour policies")
    p.add_argument("--no-dt", action="store_true", help="do not train and score the DT baseline")
    p.add_argument("--out", default="runs/lpt_connect_four", help="output folder (checkpoints, table)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 avoids spin-waits on shared CPUs)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", help="key=value (LPTConfig) or dt.key=value (DTConfig) overrides")
    args = p.parse_args(argv)
    bad = [o for o in args.overrides if "=" not in o]
    if bad:
        p.error(f"overrides must be key=value, got {bad}")
    if args.games < 1 or args.n_envs < 1:
        p.error("--games and --n-envs must be >= 1")
    if args.train_steps is not None and args.train_steps < 0:
        p.error(f"--train-steps must be >= 0 (0 leaves LPT untrained), got {args.train_steps}")
    targets = [1.0 if args.target_return is None else args.target_return, *args.sweep_targets]
    outside = [y for y in targets if not -1.0 <= y <= 1.0]
    if outside:
        p.error(f"targets must lie in [-1, 1] (a loss ... a win), got {outside}")
    return args


def load_dataset(args) -> TrajectoryDataset:
    c4_data.generate("connect-four", steps=args.steps, root=args.root, seed=args.data_seed, force=args.force,
                     workers=args.workers, progress=not args.quiet)
    return TrajectoryDataset.from_minari(c4_data.dataset_id(), root=args.root)


def make_config(args):
    """The LPT config, and the DT config matched to it (sizes, K, lr, gradient steps) unless overridden."""
    from torchrl_lpt.baselines.dt import dt_config

    cfg = get_preset("connect-four")
    if args.profile == "small":
        cfg = apply_overrides(cfg, SMALL)
    cfg = apply_overrides(cfg, [o for o in args.overrides if not o.startswith("dt.")])
    if args.train_steps is not None:  # the config carries the budget (0 included) to training, DT and the table
        cfg = dataclasses.replace(cfg, train_steps=args.train_steps)
    dt_base = dict(DT_BASE, hidden=cfg.hidden, context_length=cfg.context_length, lr=cfg.lr,
                   train_steps=cfg.train_steps, grad_clip=cfg.grad_clip)
    return cfg, dt_config(dt_base, [o[3:] for o in args.overrides if o.startswith("dt.")])


def policy_env(actor, n_boards: int):
    """ConnectFourEnv with the transforms a sequence policy needs (``is_init`` + its per-board state)."""
    from torchrl.envs import InitTracker, TransformedEnv

    env = TransformedEnv(ConnectFourEnv(batch_size=[n_boards]), InitTracker())
    env.append_transform(actor.make_tensordict_primer())
    return env


def outcome(returns: np.ndarray) -> dict:
    return {"return": float(returns.mean()), "win": float((returns > 0).mean()),
            "draw": float((returns == 0).mean()), "loss": float((returns < 0).mean())}


def run_seed(seed, args, dataset, cfg, dt_cfg, target, out: Path) -> dict:
    t0 = time.perf_counter()
    result = train(dataset, cfg, seed=seed, checkpoint=out / f"seed{seed}" / "checkpoint.pt",
                   progress=not args.quiet)
    train_time = time.perf_counter() - t0
    n_boards = min(args.n_envs, args.games)
    players = {}
    for y in [target] + [y for y in args.sweep_targets if y != target]:  # one model, planned for each target
        # cfg.plan_init's start: the best training trajectory's chain (the preset's), or posteriors near y
        start = PlanStart.from_config(cfg, result.chains(), dataset.returns, loss=result.loss, dataset=dataset,
                                      targets=[y])
        actor = make_actor(result.loss, cfg, target_return=y, plan_start=start)
        players["LPT" if y == target else f"LPT (y={y:+g})"] = (actor, policy_env(actor, n_boards))
    dt_time = None
    if not args.no_dt:
        from torchrl_lpt.baselines.dt import train_dt

        t1 = time.perf_counter()
        dt = train_dt(dataset, dt_cfg, seed=seed, progress=not args.quiet)
        dt_time = time.perf_counter() - t1
        atomic_save(dt.state_dict(), out / f"seed{seed}" / "dt.pt")
        for name, sample in (("DT", False), ("DT (sampled)", True)):
            policy = dt.policy(target, sample=sample)
            players[name] = (policy, policy_env(policy, n_boards))
    if not args.no_behaviour:
        players["specialised"] = (SpecialisedPolicy(), None)
        players[f"optimal (eps={args.epsilon:g})"] = (OptimalPolicy(epsilon=args.epsilon), None)
    scores, times = {}, {}
    for name, (policy, env) in players.items():
        t1 = time.perf_counter()
        torch.manual_seed(seed)
        returns = play_games(policy, args.games, env=env, n_envs=args.n_envs, seed=10_000 + seed)
        times[name] = time.perf_counter() - t1
        scores[name] = {**outcome(returns), "returns": returns.tolist()}
        print(f"seed {seed} {name}: return {scores[name]['return']:+.3f}, win {scores[name]['win']:.1%} "
              f"[{times[name]:.0f}s]", flush=True)
    return {"scores": scores, "train_time_s": train_time, "dt_train_time_s": dt_time, "eval_time_s": times,
            "final_train": result.history[-1] if result.history else {}}


def write_table(out: Path, dataset, cfg, dt_cfg, target, per_seed: dict, meta: dict) -> str:
    methods = list(next(iter(per_seed.values()))["scores"])
    agg = {}
    for m in methods:
        rows = [per_seed[s]["scores"][m] for s in per_seed]
        agg[m] = {f"{k}_{stat}": float(fn([r[k] for r in rows]))
                  for k in ("return", "win", "draw", "loss") for stat, fn in (("mean", np.mean), ("std", np.std))}
    lines = [f"## Connect Four vs the ESPER opponent: mean ± std over seeds {list(per_seed)}", "",
             f"dataset {c4_data.dataset_id()}: {len(dataset)} games, {int(dataset.lengths.sum())} steps; "
             f"LPT ({meta['profile']}: layers={cfg.n_layers} heads={cfg.n_heads} hidden={cfg.hidden} "
             f"K={cfg.context_length} latent={tuple(cfg.latent_shape)} batch={cfg.batch_size}), "
             f"{meta['train_steps']} gradient steps, target y={target:g}; {meta['games']} games per method and seed",
             *([] if meta.get("dt") is None else
               ["", f"DT (final-return specification, y={target:g} at every step): layers={dt_cfg.n_layers} "
                    f"heads={dt_cfg.n_heads} hidden={dt_cfg.hidden} K={dt_cfg.context_length} lr={dt_cfg.lr:g} "
                    f"batch={dt_cfg.batch_size} windows, {dt_cfg.train_steps} gradient steps; 'DT' plays its most "
                    "likely legal column, 'DT (sampled)' samples it"]),
             "", "| method | return | win | draw | loss |", "| --- | --- | --- | --- | --- |"]
    for m, a in agg.items():
        lines.append(f"| {m} | {a['return_mean']:+.3f} ± {a['return_std']:.3f} | "
                     + " | ".join(f"{a[k + '_mean']:.1%} ± {a[k + '_std']:.1%}" for k in ("win", "draw", "loss"))
                     + " |")
    table = "\n".join(lines)
    (out / "results.md").write_text(table + "\n")
    payload = {"dataset": c4_data.dataset_id(), "target_return": target, "config": cfg.to_dict(), "aggregate": agg,
               **meta, "per_seed": {str(s): v for s, v in per_seed.items()}}
    (out / "results.json").write_text(json.dumps(payload, indent=2, default=float))
    return table


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    dataset = load_dataset(args)
    if not dataset.discrete:
        raise ValueError(f"{c4_data.dataset_id()} should have discrete actions")
    cfg, dt_cfg = make_config(args)
    target = float(cfg.env_target if args.target_return is None else args.target_return)
    print(f"{dataset!r}\npreset {cfg.name} ({args.profile}): K={cfg.context_length} layers={cfg.n_layers} "
          f"hidden={cfg.hidden} latent={cfg.latent_shape} batch={cfg.batch_size}; target y={target:g}", flush=True)
    meta = {"profile": args.profile, "games": args.games, "train_steps": cfg.train_steps,
            "dataset_steps": int(dataset.lengths.sum()), "dataset_games": len(dataset),
            "data_seed": args.data_seed, "dt": None if args.no_dt else dataclasses.asdict(dt_cfg)}
    per_seed = {}
    for seed in args.seeds:
        per_seed[seed] = run_seed(seed, args, dataset, cfg, dt_cfg, target, out)
        meta["wall_time_s"] = time.perf_counter() - t_start
        table = write_table(out, dataset, cfg, dt_cfg, target, per_seed, meta)  # after every seed
    print("\n" + table + f"\n\nwall time {time.perf_counter() - t_start:.0f}s; written to {out}/results.md, "
          "results.json")
    return {"table": table, "out": out, "per_seed": per_seed}


if __name__ == "__main__":
    try:
        main()
    except (KeyError, ValueError, FileNotFoundError) as err:
        print(f"error: {err.args[0] if err.args else err}", file=sys.stderr)
        sys.exit(2)
