"""The TorchRL thread-count trap, before and after ``keep_num_threads``: seconds per DT step after an evaluation.

    python benchmarks/thread_trap.py [--steps 30]

One process, one thread asked for. Phase 1 trains the DT baseline for ``--steps`` steps;
then an evaluation builds and closes a ``SerialEnv`` (TorchRL 0.15 raises the thread count
on close) either as TorchRL leaves it ("before": the count is whatever close() set) or
inside :func:`torchrl_lpt.eval.keep_num_threads` ("after"); phase 2 trains again. Printed:
the thread count and seconds per step of each phase. Run it on a quiet machine: the cost
of the extra OpenMP thread is the spin-wait against other work on shared cores.
"""
from __future__ import annotations

import argparse
import functools
import time

import torch


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=30)
    args = p.parse_args(argv)
    import torchrl
    from torchrl.envs import SerialEnv

    from torchrl_lpt.baselines.dt import DTConfig, train_dt
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.data import Episode
    from torchrl_lpt.envs.pointmaze import make_pointmaze_torchrl_env
    from torchrl_lpt.eval import keep_num_threads

    torchrl._THREAD_POOL_INIT = max(torchrl._THREAD_POOL_INIT, 2)  # as in a script that imports torchrl first
    g = torch.Generator().manual_seed(0)
    eps = [Episode(torch.randn(200, 8, generator=g).numpy(), torch.rand(200, 2, generator=g).numpy() * 2 - 1,
                   torch.rand(200, generator=g).double().numpy()) for _ in range(64)]
    ds = TrajectoryDataset.from_episodes(eps)
    cfg = DTConfig(hidden=128, n_layers=3, batch_size=64)
    env_fn = functools.partial(make_pointmaze_torchrl_env, "maze2d-umaze", max_episode_steps=5)
    for label, guard in (("before (TorchRL's close)", False), ("after (keep_num_threads)", True)):
        torch.set_num_threads(1)
        t0 = time.perf_counter()
        train_dt(ds, cfg, steps=args.steps, progress=False)
        first = (time.perf_counter() - t0) / args.steps
        env = SerialEnv(2, env_fn)
        env.rollout(3)
        if guard:
            with keep_num_threads():
                env.close()
        else:
            env.close()
        threads = torch.get_num_threads()
        t0 = time.perf_counter()
        train_dt(ds, cfg, steps=args.steps, progress=False)
        second = (time.perf_counter() - t0) / args.steps
        print(f"{label}: threads after the evaluation {threads}; DT s/step phase 1 {first:.3f}, "
              f"phase 2 {second:.3f} ({second / first:.2f}x)", flush=True)


if __name__ == "__main__":
    main()
