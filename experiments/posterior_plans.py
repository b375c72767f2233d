"""Plans taken from the posteriors of the training trajectories whose returns are nearest the target.

    python experiments/posterior_plans.py RUN/seed0/checkpoint.pt [--root DIR] [--targets 0 data_max] [--k 16]
        [--episodes 100] [--out rows.json]

An experiment, not the paper's planner. LPT plans ``z0 ~ p(z0) p(y | z)^w`` by Langevin
(``experiments/target_sweep.py`` plays that). Under the model, ``p(z | y)`` is also
``∫ p(z | tau, y) p(tau | y) dtau``. This script estimates that integral from the data. For each
target ``y`` it takes the ``--k`` training trajectories whose returns are nearest ``y``. It infers a
fresh posterior ``z0 ~ p(z0 | tau, y_tau)`` for each, with the final model (30 Langevin steps from
noise, as the diagnostics do). Each episode then plays one of them, drawn at random, with no planning
steps. The rows have ``target_sweep.py``'s format (``w: null``), with the same episode starts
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
from torchrl_lpt.diagnostics import crop_batch, posterior_chains  # noqa: E402
from torchrl_lpt.eval import evaluate  # noqa: E402
from torchrl_lpt.factory import resolve_target, training_split  # noqa: E402


class PosteriorBankActor(LPTActor):
    """An :class:`~torchrl_lpt.LPTActor` whose plan is one of ``bank`` (``[M, *latent_shape]`` z0's), drawn per plan."""

    def __init__(self, *args, bank: torch.Tensor, seed: int = 1, **kwargs):
        super().__init__(*args, **kwargs)
        if bank.ndim != 1 + len(self.latent_shape) or tuple(bank.shape[1:]) != self.latent_shape or len(bank) == 0:
            raise ValueError(f"bank must be [M >= 1, *{self.latent_shape}], got {tuple(bank.shape)}")
        self.register_buffer("bank", bank.detach().float().clone())
        self._pick = torch.Generator().manual_seed(seed)

    def plan(self, n: int, y=None, device=None):
        z0 = self.bank[torch.randint(len(self.bank), (n,), generator=self._pick)].to(device)
        return z0, self.latent(z0)


def posterior_bank(loss, data: TrajectoryDataset, y: float, k: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Fresh posterior ``z0`` ``[k, *latent_shape]`` of the ``k`` trajectories of ``data`` whose returns are nearest
    ``y``, and those returns."""
    rows = torch.argsort((data.returns.float() - y).abs())[:k]
    keys = loss.tensor_keys
    batch = crop_batch(data.data[rows].exclude(keys.chain, keys.chain_valid), keys.mask,
                       (keys.observation, keys.action, keys.action_mask, keys.mask))
    z0, _, _ = posterior_chains(loss, batch, n_chains=1, n_steps=30, generator=torch.Generator().manual_seed(seed))
    return z0[0].detach(), data.returns[rows].float()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--root", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--targets", nargs="+", default=["0", "data_max"])
    p.add_argument("--k", type=int, default=16, help="training trajectories per target (nearest returns)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    if args.k < 1:
        p.error(f"--k must be >= 1, got {args.k}")
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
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
    make_env, _ = example_env_factory()(train, state["spec"]["source"], args.root)
    print(f"plans: fresh posteriors of the {args.k} training trajectories nearest each target, one per episode")
    print("| y | returns of the k | r(U(z)) | score | return | success |\n| --- | --- | --- | --- | --- | --- |")
    rows = []
    for t, y in targets:
        bank, returns = posterior_bank(loss, train, y, args.k)
        actor = PosteriorBankActor(loss.prior, loss.trajectory_generator, loss.return_head, target_return=y,
                                   bank=bank).eval()
        with torch.no_grad():  # r(U(z)) of the whole bank (drawing from it here would shift the episodes' draws)
            pred = float(loss.predict_return(actor.latent(actor.bank)).mean())
        r = evaluate(actor, make_env, episodes=args.episodes, n_envs=args.episodes, seed=0,
                     ref_scores=train.ref_scores, max_steps=cfg.max_episode_steps, parallel=False)
        row = {"target": t, "y": y, "w": None, "k": args.k, "bank_returns": returns.tolist(),
               "plan_return_pred": pred, "score": r.score, "return_mean": float(r.returns.mean()),
               "returns": r.returns.tolist(), "success": None if r.success is None else float(r.success.mean()),
               "successes": None if r.success is None else r.success.astype(bool).tolist()}
        rows.append(row)
        success = "-" if row["success"] is None else f"{row['success']:.0%}"
        print(f"| {t} ({y:.3g}) | {returns.min():.3g}-{returns.max():.3g} | {pred:.3g} | {r.score:.1f} | "
              f"{row['return_mean']:.1f} | {success} |", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"policy": "lpt-posteriors", "k": args.k, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
