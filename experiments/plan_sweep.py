"""Which choices make the generator use the plan? One training per variant, then the diagnostics.

    python experiments/plan_sweep.py --out runs/plan_sweep [--steps 1500] [--resume] [key=value ...] [--variants v0 ...]

Each variant is a set of ``LPTConfig`` overrides on the maze2d-umaze preset with the
example's small CPU profile. It trains on a generated maze2d-umaze dataset (seed 0),
measures :func:`torchrl_lpt.diagnostics.plan_diagnostics` on held-out trajectories
(a second dataset generated with seed 1) and scores LPT / LPT-EI in the env.
Results go to ``OUT/results.json`` (one entry per finished variant; ``--resume``
skips them and continues unfinished trainings from their checkpoints). ``key=value`` overrides (the
example's parser) apply on top of every variant.

The variants v4 (``action_token_dropout=0.5``) and v7 (``langevin_grad_clip=100``) of experiments/LOG.md's
table used options removed from ``LPTConfig`` in 0.1.x; their rows stand as measured at the time.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

from lpt_d4rl import SMALL  # noqa: E402  (the example's CPU profile)

from torchrl_lpt.config import apply_overrides  # noqa: E402
from torchrl_lpt.data import TrajectoryDataset  # noqa: E402
from torchrl_lpt.diagnostics import plan_diagnostics  # noqa: E402
from torchrl_lpt.envs.pointmaze import make_pointmaze_torchrl_env  # noqa: E402
from torchrl_lpt.eval import evaluate  # noqa: E402
from torchrl_lpt.factory import make_actor  # noqa: E402
from torchrl_lpt.generators import get_generator  # noqa: E402
from torchrl_lpt.presets import get_preset  # noqa: E402
from torchrl_lpt.planning import PlanStart, best_chain  # noqa: E402
from torchrl_lpt.train import train  # noqa: E402

# The sweep's variants were measured at the umaze preset's one layer (experiments/LOG.md, "Diagnostics before and after"), before the
# example's small profile raised the generator to its DT baseline's two: keep it, so the table reproduces.
BASE = dict(SMALL, return_sigma=0.1, n_layers=1)
# Every variant names both options: the presets' defaults changed to v2's after this sweep.
PAPER = dict(latent_init="gpt", action_std=1.0)
VARIANTS = {
    "v0_current": dict(PAPER),
    "v1_init": dict(PAPER, latent_init="default"),
    "v8_std_only": dict(PAPER, action_std=0.5),
    "v2_init_std": dict(latent_init="default", action_std=0.5),
    "v3_init_std_step": dict(latent_init="default", action_std=0.5, langevin_step_size=0.3, plan_step_size=0.3),
    "v5_init_std_k4": dict(latent_init="default", action_std=0.5, context_length=4),
    "v6_init_std_k1": dict(latent_init="default", action_std=0.5, context_length=1),
}


def dataset(root: Path, steps: int, seed: int) -> TrajectoryDataset:
    get_generator("maze2d-umaze").generate("maze2d-umaze", steps=steps, root=root, seed=seed, progress=False)
    return TrajectoryDataset.from_minari("torchrl_lpt/maze2d-umaze-v0", root=root)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/plan_sweep")
    p.add_argument("--data", default="runs/plan_sweep_data")
    p.add_argument("--dataset-steps", type=int, default=100_000)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--resume", action="store_true")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="LPTConfig overrides on top of every variant, as examples/lpt_d4rl.py takes them")
    args = p.parse_intermixed_args(argv)
    try:  # every variant's config is made before any training: a bad key costs nothing
        configs = {name: apply_overrides(apply_overrides(get_preset("maze2d-umaze"), {**BASE, **VARIANTS[name]}),
                                         args.overrides) for name in args.variants}
    except (KeyError, ValueError) as err:
        p.error(err.args[0] if err.args else str(err))
    torch.set_num_threads(1)
    out, data = Path(args.out), Path(args.data)
    out.mkdir(parents=True, exist_ok=True)
    train_ds = dataset(data / "train", args.dataset_steps, 0)
    held = dataset(data / "heldout", args.dataset_steps // 5, 1)
    order = torch.randperm(len(held), generator=torch.Generator().manual_seed(0))[:128]
    heldout = held.data[order]
    top = held.data[torch.argsort(held.returns, descending=True)[:32]]
    target = float(train_ds.returns.max())
    results_path = out / "results.json"
    results = json.loads(results_path.read_text()) if args.resume and results_path.exists() else {}
    make_env = functools.partial(make_pointmaze_torchrl_env, "maze2d-umaze")
    for name in args.variants:
        if name in results:
            print(f"{name}: done, skipped")
            continue
        cfg = configs[name]
        t0 = time.perf_counter()
        res = train(train_ds, cfg, steps=args.steps, seed=args.seed, checkpoint=out / name / "checkpoint.pt",
                    resume=args.resume, checkpoint_every=250, progress=True)
        train_s = time.perf_counter() - t0
        loss, chains = res.loss, res.chains()
        start = PlanStart(chain=best_chain(chains, train_ds.returns))  # the best chain (noise before any)
        diag = plan_diagnostics(loss, heldout, top=top, target_return=target, plan_start=start,
                                plan_steps=cfg.plan_langevin_steps, plan_step_size=cfg.plan_step_size)
        diag_ei = plan_diagnostics(loss, heldout, top=top, target_return=target, plan_start=start,
                                   guidance_weight=cfg.guidance_weight_ei,
                                   plan_steps=cfg.plan_langevin_steps, plan_step_size=cfg.plan_step_size)
        print(f"{name}: {diag.format()}")
        scores = {}
        for label, w in (("LPT", cfg.guidance_weight), ("LPT-EI", cfg.guidance_weight_ei)):
            actor = make_actor(loss, cfg, target_return=target, guidance_weight=w, plan_start=start)
            r = evaluate(actor, make_env, episodes=args.episodes, n_envs=args.episodes, seed=args.seed,
                         ref_scores=train_ds.ref_scores, max_steps=cfg.max_episode_steps, parallel=False)
            scores[label] = {"score": r.score, "success": float(r.success.mean()), "returns": r.returns.tolist()}
            print(f"{name} {label}: score {r.score:.1f} success {r.success.mean():.0%}")
        results[name] = {"overrides": VARIANTS[name], "cli_overrides": args.overrides, "train_s": train_s,
                         "diagnostics": diag.to_dict(),
                         "diagnostics_ei": diag_ei.to_dict(), "scores": scores, "steps": args.steps,
                         "final_train": res.history[-1] if res.history else {}}
        results_path.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
