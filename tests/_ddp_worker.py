"""One rank of the 2-process gloo run of tests/core/test_distributed.py (launched by torchrun).

Trains the tiny model of ``CFG`` for ``STEPS`` steps through :func:`torchrl_lpt.train.train`
and saves, per rank, every batch the loss saw with the ``z0`` it sampled, the gradient of
step 1 (rank 0, read at the step-1 evaluation), the final parameters and the rank's own
chain columns. Then a run of ``LONG`` steps gets Ctrl-C (SIGINT) on rank 0 alone during its
step-3 evaluation; the same 2 ranks resume it to the end, next to a run straight to the end.
"""
import signal
import sys
from pathlib import Path

import torch

torch.set_num_threads(1)
sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parent / "core")]  # test_train

import torch.distributed as dist  # noqa: E402

from test_train import toy  # noqa: E402
from torchrl_lpt import LPTLoss  # noqa: E402
from torchrl_lpt.presets import get_preset  # noqa: E402
from torchrl_lpt.train import train  # noqa: E402

# no dropout and no clipping: the step-1 gradient is then a function of the batch and z0 alone
CFG = get_preset("maze2d-umaze", hidden=16, n_heads=2, latent_dim=8, batch_size=4, langevin_steps=2, prior="mlp",
                 dropout=0.0, grad_clip=None)
STEPS, SEED, LONG = 3, 3, 6
LENGTHS = (5, 6, 7, 8, 9, 4, 3, 6, 7, 5)


def dataset():
    return toy(lengths=LENGTHS)


def main(out: Path) -> None:
    first_batches = []
    forward = LPTLoss.forward

    def first_batch(self, td):
        first_batches.append(td.select("index", "z0_chain", "z0_chain_valid").clone())
        return forward(self, td)

    # a checkpoint one process wrote (the test did, at step 2): 2 ranks continue from its chains
    LPTLoss.forward = first_batch
    from_one = train(dataset(), CFG, steps=3, seed=SEED, checkpoint=out / "one.pt", resume=True, progress=False)
    LPTLoss.forward = forward
    try:  # a foreign checkpoint (the test wrote it): rank 0 reads it, every rank must raise its error
        train(dataset(), CFG, steps=1, checkpoint=out / "foreign.pt", resume=True, progress=False)
        foreign = None
    except ValueError as err:
        foreign = str(err)
    records, grads = [], {}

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
    LPTLoss.forward = forward
    rank = dist.get_rank()

    def ctrl_c_at_step_3(step, loss, chains):  # rank 0 only: evaluation runs there
        if step == 3:
            signal.raise_signal(signal.SIGINT)
        return {}

    kw = dict(steps=LONG, seed=SEED, checkpoint=out / "interrupted.pt", eval_fn=ctrl_c_at_step_3, eval_every=1,
              progress=False)
    try:
        train(dataset(), CFG, **kw)
        stopped = None
    except KeyboardInterrupt as err:
        stopped = str(err)
    resumed = train(dataset(), CFG, **{**kw, "resume": True, "eval_fn": lambda *a: {}})
    straight = train(dataset(), CFG, steps=LONG, seed=SEED, progress=False)
    torch.save({"records": records, "grads": grads, "rank": rank, "world_size": dist.get_world_size(),
                "state": {k: v.clone() for k, v in result.loss.state_dict().items()},
                "chains": result.chains(), "stopped": stopped, "foreign": foreign,
                "from_one": (from_one.step, first_batches),
                "resumed": (resumed.loss.state_dict(), resumed.chains()),
                "straight": (straight.loss.state_dict(), straight.chains())}, out / f"rank{rank}.pt")
    dist.destroy_process_group()


if __name__ == "__main__":
    main(Path(sys.argv[1]))
