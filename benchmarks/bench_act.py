"""Planning (z inference) and acting: model time per env-step, cached vs window recompute vs full history.

``python -m benchmarks.bench_act [--quick] [--threads N]``. The environments are simulated (random
observations), so the figures are the actor's own time, tensordict handling included.
"""
from __future__ import annotations

import dataclasses
import statistics
import time

from .common import HOPPER, HOPPER_SPLIT, Table, build_model, cli, make_actor, measure, peak_rss_mb, runner


def measure_plan(spec: dict) -> dict:
    """Worker task: median time of ``actor.plan(n)`` (``cfg.plan_steps`` Langevin steps) for each ``n``."""
    from .common import config_from_dict

    cfg = config_from_dict(spec["cfg"])
    actor = make_actor(cfg)
    out = {}
    for n in spec["n_envs"]:
        out[str(n)] = measure(lambda: actor.plan(n), repeats=spec["repeats"], warmup=1)
    return out


def measure_act(spec: dict) -> dict:
    """Worker task: ``n_envs`` envs for ``steps`` steps; model time of every actor call."""
    import torch
    from tensordict import TensorDict

    from .common import config_from_dict

    cfg = config_from_dict(spec["cfg"])
    actor = make_actor(cfg, kv_cache=spec["kv_cache"], plan_steps=1)
    N, steps = spec["n_envs"], spec["steps"]
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(steps + 1, N, cfg.obs_dim, generator=g)
    td = TensorDict({"observation": obs[0], "is_init": torch.ones(N, 1, dtype=torch.bool)}, [N])
    not_init = torch.zeros(N, 1, dtype=torch.bool)
    with torch.no_grad():
        out = actor(td)  # episode start: plans (1 Langevin step: planning is timed separately)
        times, cpu = [], []
        for t in range(1, steps + 1):
            nxt = out.get("next")
            td = TensorDict({k: nxt.get(k) for k in actor.state_keys}, [N])
            td.set("observation", obs[t])
            td.set("is_init", not_init)
            w0, c0 = time.perf_counter(), time.process_time()
            out = actor(td)
            times.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
    return {"median_step_s": statistics.median(times), "mean_step_s": statistics.fmean(times),
            "per_env_step_s": statistics.fmean(times) / N, "mean_step_cpu_s": statistics.fmean(cpu),
            "per_env_step_cpu_s": statistics.fmean(cpu) / N, "steps": steps, "n_envs": N,
            "peak_rss_mb": peak_rss_mb()}


def measure_full_history(spec: dict) -> dict:
    """Worker task: the official loop's acting cost, batch 1, whole history through the model at step ``t``.

    Timed at a uniform grid of ``t`` (cost grows linearly with ``t``); the episode's mean cost per
    step is the trapezoidal mean over the grid.
    """
    import torch

    from .common import config_from_dict
    from .reference import full_history_action

    cfg = config_from_dict(spec["cfg"])
    _, gen, _ = build_model(cfg)
    gen = gen.module.eval()
    z = torch.randn(1, *cfg.latent_shape)
    grid, costs, cpu = spec["grid"], [], []
    for t in grid:
        o, a = torch.randn(1, t, cfg.obs_dim), torch.randn(1, t, cfg.action_dim)
        m = measure(lambda: full_history_action(gen, o, a, z), repeats=spec["repeats"], warmup=1)
        costs.append(m["wall_s"])
        cpu.append(m["cpu_s"])

    def mean(c):  # trapezoidal mean over the grid = mean cost per step of an episode
        return sum((c[i] + c[i + 1]) / 2 * (grid[i + 1] - grid[i]) for i in range(len(grid) - 1)) / (grid[-1] - grid[0])

    return {"grid": grid, "step_s": costs, "step_cpu_s": cpu, "episode_mean_step_s": mean(costs),
            "episode_mean_step_cpu_s": mean(cpu), "last_step_s": costs[-1]}


def tables(*, threads: int = 1, quick: bool = False, tune_malloc: bool = True, isolated: bool = True,
           configs=(HOPPER, HOPPER_SPLIT), n_envs: int = 16, episode: int = 1000) -> tuple[list, list]:
    run, raw = runner(isolated), []
    common = dict(threads=threads, tune_malloc=tune_malloc)

    plan = Table(f"Planning: z ~ p(z0 | y) ({configs[0].plan_steps} Langevin steps through the UNet prior), "
                 f"{threads} thread(s)", ["n envs", "wall s", "CPU s", "wall s / env"])
    r = run("plan", dict(common, cfg=dataclasses.asdict(configs[0]), n_envs=[1, n_envs], repeats=2 if quick else 5))
    raw.append({"task": "plan", **r})
    for n in (1, n_envs):
        plan.add(n, r[str(n)]["wall_s"], r[str(n)]["cpu_s"], r[str(n)]["wall_s"] / n)
    n_z, d_z = configs[0].latent_shape
    plan.notes.append(f"latent {(n_z, d_z)} (UNet over {n_z * d_z} values); target <= 0.1 s for 16 envs.")

    act = Table(f"Acting: {n_envs} envs x {episode} steps, model time per env-step, {threads} thread(s)",
                ["implementation", "windows", "batch", "ms / call", "us / env-step", "CPU us / env-step",
                 "speed-up (wall)", "speed-up (CPU)"])
    grid = [1] + list(range(episode // 10, episode + 1, episode // 10))
    for cfg in configs:
        base = run("full_history", dict(common, cfg=dataclasses.asdict(cfg), grid=grid, repeats=1 if quick else 3))
        rows = {}
        for kv_cache in (True, False):
            steps = episode if kv_cache else min(episode, 100 if quick else 250)
            rows[kv_cache] = run("act", dict(common, cfg=dataclasses.asdict(cfg), n_envs=n_envs, steps=steps,
                                             kv_cache=kv_cache))
        raw.append({"task": "act", "cfg": cfg.label(), "full_history": base, "cached": rows[True],
                    "recompute": rows[False]})
        b, bc = base["episode_mean_step_s"], base["episode_mean_step_cpu_s"]
        act.add("full history, batch 1 (official loop)", cfg.label(), 1, b * 1e3, b * 1e6, bc * 1e6, 1.0, 1.0)
        for name, r in (("recompute K-step window", rows[False]), ("KV cache (default)", rows[True])):
            act.add(name, cfg.label(), n_envs, r["mean_step_s"] * 1e3, r["per_env_step_s"] * 1e6,
                    r["per_env_step_cpu_s"] * 1e6, b / r["per_env_step_s"], bc / r["per_env_step_cpu_s"])
        act.notes.append(f"{cfg.label()}: full history costs {base['step_s'][0] * 1e3:.1f} ms at step 1 and "
                         f"{base['last_step_s'] * 1e3:.0f} ms at step {episode} "
                         f"(episode mean from a {len(grid)}-point grid).")
    act.notes.append(f"KV cache over all {episode} steps; window recompute over the first "
                     f"{min(episode, 100 if quick else 250)} (its cost does not depend on t). Target: KV cache >= 100x "
                     "the full-history baseline.")
    return [plan, act], raw


if __name__ == "__main__":
    cli(__doc__, tables)
