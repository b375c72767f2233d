"""Train LPT with TorchRL's ``Trainer`` (torchrl.trainers), persistent chains included.

    python examples/lpt_trainer.py                                   # maze2d-umaze, 200 steps, small model
    python examples/lpt_trainer.py --dataset maze2d-medium --steps 1000 --out runs/trainer
    python examples/lpt_trainer.py --reduction none                  # one loss per trajectory

The data, model and optimizer come from the package's factory, as ``examples/lpt_d4rl.py`` builds them
(the dataset's preset with its CPU-sized ``--profile small`` overrides); the loop is TorchRL's
``Trainer`` with :class:`torchrl_lpt.trainers.LPTOptimizationStepper`, which samples whole trajectories,
runs the Langevin posterior, takes the MLE step and writes the chains back. At the end the model is
written as a checkpoint that ``python -m torchrl_lpt.diagnostics`` and the actor factories read.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description="Train LPT with TorchRL's Trainer (torchrl.trainers).")
    p.add_argument("--dataset", default="maze2d-umaze", help="a dataset generator's name, e.g. maze2d-umaze")
    p.add_argument("--dataset-steps", type=int, default=30_000, help="transitions of the generated dataset")
    p.add_argument("--steps", type=int, default=200, help="optimization steps")
    p.add_argument("--reduction", choices=("mean", "none"), default="mean", help="LPTLoss reduction")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/lpt_trainer", help="folder of the checkpoint")
    p.add_argument("--root", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    args = p.parse_args(argv)
    for flag in ("dataset_steps", "steps"):
        if getattr(args, flag) < 1:
            p.error(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    import torch

    from torchrl_lpt.checkpoint import save_checkpoint
    from torchrl_lpt.config import apply_overrides
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.factory import build_loss, dataset_spec, make_optimizer, make_scheduler
    from torchrl_lpt.generators import GENERATORS, get_generator
    from torchrl_lpt.presets import preset_for
    from torchrl_lpt.trainers import lpt_trainer

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from lpt_d4rl import SMALL, SMALL_MIN_LAYERS  # the example's CPU profile

    if args.dataset not in GENERATORS:
        raise SystemExit(f"--dataset {args.dataset!r}: expected a generator, one of {sorted(GENERATORS)}")
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    path = get_generator(args.dataset).generate(args.dataset, steps=args.dataset_steps, root=args.root)
    dataset_id = json.loads((Path(path) / "data" / "metadata.json").read_text())["dataset_id"]
    dataset = TrajectoryDataset.from_minari(dataset_id, root=args.root)
    cfg = preset_for(dataset_id)
    cfg = apply_overrides(cfg, dict(SMALL, n_layers=max(cfg.n_layers, SMALL_MIN_LAYERS), train_steps=args.steps))
    spec = dataset_spec(dataset)

    loss = build_loss(spec, cfg, reduction=args.reduction)  # prior, generator, return head in an LPTLoss
    rb = dataset.replay_buffer(cfg.batch_size, sampler=cfg.sampler, latent_shape=cfg.latent_shape)
    optimizer = make_optimizer(loss, cfg)
    scheduler = make_scheduler(optimizer, cfg, args.steps)
    trainer = lpt_trainer(loss, rb, optimizer, steps=args.steps, grad_clip=cfg.grad_clip, scheduler=scheduler)
    trainer.train()

    valid = rb.storage["z0_chain_valid"]
    chains = {"z0_chain": rb.storage["z0_chain"][: len(dataset)].clone(), "z0_chain_valid": valid[: len(dataset)].clone()}
    ckpt = save_checkpoint(Path(args.out) / "checkpoint.pt", loss=loss, optimizer=optimizer, scheduler=scheduler,
                           step=args.steps, chains=chains, spec=spec, cfg=cfg)
    print(f"{args.steps} steps on {dataset_id} ({len(dataset)} trajectories, {int(valid.sum())} with a persistent "
          f"chain); checkpoint {ckpt}\nplan diagnostics: python -m torchrl_lpt.diagnostics {ckpt}")
    return {"checkpoint": ckpt, "chains_valid": int(valid.sum()), "loss": loss}


if __name__ == "__main__":
    main()
