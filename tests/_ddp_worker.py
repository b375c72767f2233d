"""One rank of the 2-process gloo run of tests/test_distributed.py (launched by torchrun).

Trains the tiny model of ``CFG`` for ``STEPS`` steps through :func:`torchrl_lpt.train.train`
and saves, per rank, every batch the loss saw with the ``z0`` it sampled, the gradient of
step 1 (rank 0, read at the step-1 evaluation), the final parameters and the rank's own
chain columns.
"""
import sys
from pathlib import Path

import torch

torch.set_num_threads(1)
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch.distributed as dist  # noqa: E402

from test_train import toy  # noqa: E402
from torchrl_lpt import LPTLoss  # noqa: E402
from torchrl_lpt.config import get_preset  # noqa: E402
from torchrl_lpt.train import train  # noqa: E402

# no dropout and no clipping: the step-1 gradient is then a function of the batch and z0 alone
CFG = get_preset("maze2d-umaze", hidden=16, n_heads=2, latent_dim=8, batch_size=4, langevin_steps=2, prior="mlp",
                 dropout=0.0, grad_clip=None)
STEPS, SEED = 3, 3
LENGTHS = (5, 6, 7, 8, 9, 4, 3, 6, 7, 5)


def dataset():
    return toy(lengths=LENGTHS)


def main(out: Path) -> None:
    records, grads = [], {}
    forward = LPTLoss.forward

    def recording_forward(self, td):
        result = forward(self, td)
        records.append({"sample": td.detach().clone(), "z0": result["z0"].detach().clone()})
        return result

    def eval_fn(step, loss, chains):
        if step == 1:
            grads.update({k: p.grad.clone() for k, p in loss.named_parameters()})
        return {}

    LPTLoss.forward = recording_forward
    result = train(dataset(), CFG, steps=STEPS, seed=SEED, checkpoint=out / "checkpoint.pt", eval_fn=eval_fn,
                   eval_every=1, progress=False)
    rank = dist.get_rank()
    torch.save({"records": records, "grads": grads, "rank": rank, "world_size": dist.get_world_size(),
                "state": {k: v.clone() for k, v in result.loss.state_dict().items()},
                "chains": result.chains()}, out / f"rank{rank}.pt")
    dist.destroy_process_group()


if __name__ == "__main__":
    main(Path(sys.argv[1]))
