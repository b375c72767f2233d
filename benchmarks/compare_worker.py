"""One measurement of one source tree, in a fresh process, for :mod:`benchmarks.compare`.

``python benchmarks/compare_worker.py ROOT TASK '<json spec>'`` imports ``torchrl_lpt`` and ``benchmarks.common``
from ``ROOT`` (the working tree or a checked-out git ref), so that the model is the one that tree builds, while
the timed loops below are the same for both sides. Prints one JSON line. Written against the interface both
sides share since e971aab: ``benchmarks.common.build_model / trajectory_batch / setup / ModelConfig``,
``LPTLoss(prior, generator, head, langevin_steps=, langevin_steps_persistent=)``,
``LPTActor(prior, generator, head, target_return=, kv_cache=, langevin_steps=)`` and ``actor.state_keys``.
"""
from __future__ import annotations

import dataclasses
import json
import os
import resource
import statistics
import sys
import time


def _import_tree(root: str):
    # this file's own folder must not shadow the measured tree's packages
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != here]
    sys.path.insert(0, root)
    import benchmarks.common as common
    import torchrl_lpt

    if not os.path.abspath(torchrl_lpt.__file__).startswith(os.path.abspath(root)):
        raise SystemExit(f"compare_worker: torchrl_lpt came from {torchrl_lpt.__file__}, not from {root}")
    return common


def _config(common, d: dict):
    """The side's ``ModelConfig`` from the fields it knows (a field it lacks keeps its meaning: the default)."""
    fields = {f.name for f in dataclasses.fields(common.ModelConfig)}
    d = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in fields}
    return common.ModelConfig(**d)


def _cpu_wall():
    return time.process_time(), time.perf_counter()


def task_train(common, cfg, spec: dict) -> dict:
    """Median CPU / wall seconds of a training step (LPTLoss + backward + Adam) and the process's peak RSS. The
    loss's outputs are the training loop's (``TrainingRun`` logs no ``energy_after``): a tree whose loss skips
    an unselected diagnostic is timed without it, an older one pays for it as its training loop did."""
    import torch

    from torchrl_lpt import LPTLoss

    prior, gen, head = common.build_model(cfg)
    loss = LPTLoss(prior, gen, head, langevin_steps=cfg.langevin_steps, langevin_steps_persistent=cfg.langevin_steps)
    try:
        loss.select_out_keys(*(k for k in loss.out_keys if k != "energy_after"))
    except (RuntimeError, AttributeError):  # a tree whose loss has no select_out_keys: it computes everything
        pass
    opt = torch.optim.Adam(loss.parameters(), lr=1e-4)
    td = common.trajectory_batch(cfg, spec["batch"], spec["T"])
    # spec["lengths"]: one batch per repeat, trajectories of these valid lengths right-padded to the longest (as
    # the trainer's CropToLongest leaves them; the mean over the batches is reported: they differ); otherwise
    # every step on the same full-length batch
    lengths = spec.get("lengths")
    batches = [td] if not lengths else [
        td.apply(lambda x, n=max(l): x[:, :n] if x.ndim >= 2 else x.clone())
        .set("mask", torch.arange(max(l))[None] < torch.tensor(l)[:, None]) for l in lengths]

    def step(batch):
        out = loss(batch)
        opt.zero_grad()
        (out["loss_action"] + out["loss_return"]).backward()
        opt.step()

    for _ in range(spec.get("warmup", 1)):
        step(batches[0])
    cpu, wall = [], []
    for r in range(spec["repeats"]):
        c0, w0 = _cpu_wall()
        step(batches[r % len(batches)])
        c1, w1 = _cpu_wall()
        cpu.append(c1 - c0)
        wall.append(w1 - w0)
    average = statistics.mean if lengths else statistics.median
    return {"cpu_s": average(cpu), "wall_s": average(wall),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _actor(cfg, plan_steps: int):
    from torchrl_lpt.actor import LPTActor

    import benchmarks.common as common

    prior, gen, head = common.build_model(cfg)
    return LPTActor(prior, gen, head, target_return=1.0, kv_cache=True, langevin_steps=plan_steps).eval()


def task_plan(common, cfg, spec: dict) -> dict:
    """Median CPU / wall seconds of ``actor.plan(n)`` (``cfg.plan_steps`` Langevin steps through the prior)."""
    actor = _actor(cfg, cfg.plan_steps)
    n = spec["n_envs"]
    actor.plan(n)
    cpu, wall = [], []
    for _ in range(spec["repeats"]):
        c0, w0 = _cpu_wall()
        actor.plan(n)
        c1, w1 = _cpu_wall()
        cpu.append(c1 - c0)
        wall.append(w1 - w0)
    return {"cpu_s": statistics.median(cpu), "wall_s": statistics.median(wall)}


def task_act(common, cfg, spec: dict) -> dict:
    """CPU / wall time per actor call, ``n_envs`` envs for ``steps`` steps after an episode start (KV cache; the
    plan, 1 Langevin step, is not timed), as ``benchmarks.bench_act.measure_act``; also by stretch of ``t``."""
    import torch
    from tensordict import TensorDict

    actor = _actor(cfg, 1)
    N, steps = spec["n_envs"], spec["steps"]
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(steps + 1, N, cfg.obs_dim, generator=g)
    td = TensorDict({"observation": obs[0], "is_init": torch.ones(N, 1, dtype=torch.bool)}, [N])
    not_init = torch.zeros(N, 1, dtype=torch.bool)
    cpu, wall = [], []
    with torch.no_grad():
        out = actor(td)
        for t in range(1, steps + 1):
            nxt = out.get("next")
            td = TensorDict({k: nxt.get(k) for k in actor.state_keys}, [N])
            td.set("observation", obs[t])
            td.set("is_init", not_init)
            c0, w0 = _cpu_wall()
            out = actor(td)
            c1, w1 = _cpu_wall()
            cpu.append(c1 - c0)
            wall.append(w1 - w0)
    tenth = max(1, steps // 10)
    return {"cpu_s": statistics.fmean(cpu), "wall_s": statistics.fmean(wall),
            "cpu_s_first": statistics.fmean(cpu[:tenth]), "cpu_s_last": statistics.fmean(cpu[-tenth:])}


TASKS = {"train": task_train, "plan": task_plan, "act": task_act}


def main(argv: list[str]) -> None:
    root, task, spec = argv[0], argv[1], json.loads(argv[2])
    common = _import_tree(root)
    common.setup(spec.get("threads", 1), spec.get("tune_malloc", True))
    import torch

    cfg = _config(common, spec["cfg"])
    res = TASKS[task](common, cfg, spec)
    res["threads"] = torch.get_num_threads()
    print(json.dumps(res))


if __name__ == "__main__":
    main(sys.argv[1:])
