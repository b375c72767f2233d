"""``torch.compile`` against eager: seconds per training step and per action, first-call compile time, graph breaks.

``python -m benchmarks.bench_compile [--backend aot_eager|inductor] [--threads N] [--timeout S]``, or
``python benchmarks/run.py --only compile``. Each (what, mode) pair runs in a fresh process (so that
no compiled code or dynamo cache leaks from one into the other) with a time limit: a compile that
does not finish in ``--timeout`` seconds is reported as such, not waited for. Small model (the
tiny config, batch 4 of 20 steps, 4 envs acting), a few minutes on 2 CPU cores.

What is compiled is what a TorchRL user compiles: the loss's forward (``torch.compile(loss)``, the
backward and Adam step then run through the compiled graph's autograd) and the actor
(``torch.compile(actor)``). Graph breaks are dynamo's own count
(``torch._dynamo.utils.counters["graph_break"]``) over the measured calls.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/bench_compile.py`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "benchmarks"

from .common import ROOT, TINY, Table, build_model, machine_info, make_actor, trajectory_batch  # noqa: E402
from .common import measure as timed  # noqa: E402

# Langevin steps equal from noise and from a chain (as the official code's 3 / 3): the compiled
# sampler then runs exactly the eager one's steps (see LPTLoss.sample_posterior)
CONFIG = dataclasses.replace(TINY, langevin_steps=2)
BATCH, T, N_ENVS = 4, 20, 4


def _counters() -> tuple[int, int]:
    from torch._dynamo.utils import counters

    return sum(counters["graph_break"].values()), counters["stats"]["unique_graphs"]


def measure(what: str, backend: str | None, threads: int, repeats: int, trace_autograd: bool = False) -> dict:
    """One measurement in this process: ``what`` = "train" or "act", ``backend`` None = eager."""
    import torch
    from tensordict import TensorDict

    from torchrl_lpt import LPTLoss

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = CONFIG
    if backend is not None and trace_autograd:
        # the Langevin sampler's autograd.grad inside the graph: fewer breaks (2), a far longer compile
        torch._dynamo.config.trace_autograd_ops = True
    if what == "train":
        prior, gen, head = build_model(cfg)
        loss = LPTLoss(prior, gen, head, langevin_steps=cfg.langevin_steps,
                       langevin_steps_persistent=cfg.langevin_steps, check_inputs=backend is None)
        opt = torch.optim.Adam(loss.parameters(), lr=1e-4)
        td = trajectory_batch(cfg, BATCH, T)
        td["z0_chain"] = torch.randn(BATCH, *cfg.latent_shape)
        td["z0_chain_valid"] = torch.arange(BATCH) % 2 == 0  # a mixed batch: warm and fresh chains
        forward = loss if backend is None else torch.compile(loss, backend=backend)

        def call():
            out = forward(td)
            opt.zero_grad()
            (out["loss_action"] + out["loss_return"]).backward()
            opt.step()
    else:
        actor = make_actor(cfg, plan_steps=1)
        forward = actor if backend is None else torch.compile(actor, backend=backend)
        g = torch.Generator().manual_seed(0)
        td = TensorDict({"observation": torch.randn(N_ENVS, cfg.obs_dim, generator=g),
                         "is_init": torch.ones(N_ENVS, 1, dtype=torch.bool)}, [N_ENVS])
        state = {"td": forward(td)}  # the episode start (planning), not timed

        def call():
            nxt = state["td"].get("next")
            td = TensorDict({k: nxt.get(k) for k in actor.state_keys}, [N_ENVS])
            td.set("observation", torch.randn(N_ENVS, cfg.obs_dim, generator=g))
            td.set("is_init", torch.zeros(N_ENVS, 1, dtype=torch.bool))
            state["td"] = forward(td)

    w0 = time.perf_counter()
    call()  # the first call compiles
    first = time.perf_counter() - w0
    call()  # a recompile, if any, happens here (the second call's state)
    res = timed(call, repeats=repeats, warmup=0)
    breaks, graphs = _counters() if backend is not None else (0, 0)
    return dict(res, first_s=first, graph_breaks=breaks, graphs=graphs)


def run_one(what: str, backend: str | None, threads: int, repeats: int, timeout: float,
            trace_autograd: bool = False) -> dict:
    spec = json.dumps(dict(what=what, backend=backend, threads=threads, repeats=repeats, trace_autograd=trace_autograd))
    cmd = [sys.executable, "-m", "benchmarks.bench_compile", "--worker", spec]
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"timeout": True, "elapsed_s": time.perf_counter() - t0}
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"rc {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(*, threads: int = 1, quick: bool = False, backend: str = "aot_eager", timeout: float = 300,
          what: tuple = ("train", "act"), trace_autograd: bool = False, **_) -> tuple[Table, dict]:
    repeats = 3 if quick else 8
    cols = ["what", "mode", "s per call (wall)", "s per call (CPU)", "first call s", "graph breaks", "graphs",
            "compiled / eager (wall)", "compiled / eager (CPU)"]
    t = Table(f"torch.compile vs eager, tiny model ({CONFIG.langevin_steps} Langevin steps, batch {BATCH} x T={T}; "
              f"acting {N_ENVS} envs), {threads} thread(s)", cols)
    raw = {}
    for name, label in (("train", "training step"), ("act", f"action ({N_ENVS} envs)")):
        if name not in what:
            continue
        eager = run_one(name, None, threads, repeats, timeout)
        comp = run_one(name, backend, threads, repeats, timeout, trace_autograd)
        raw[name] = {"eager": eager, backend: comp}
        t.add(label, "eager", eager.get("wall_s", float("nan")), eager.get("cpu_s", float("nan")),
              eager.get("first_s", float("nan")), "-", "-", "-", "-")
        if "wall_s" in comp and "wall_s" in eager:
            wall, cpu = comp["wall_s"] / eager["wall_s"], comp["cpu_s"] / eager["cpu_s"]
            t.add(label, backend, comp["wall_s"], comp["cpu_s"], comp["first_s"], comp["graph_breaks"],
                  comp["graphs"], wall, cpu)
            # on a shared machine the CPU time is the steadier measure (benchmarks/common.py): it decides
            t.notes.append(f"{label}: compiled ({backend}) takes {cpu:.2f}x eager's CPU time per call ({wall:.2f}x "
                           "its wall time): " + ("compile pays" if max(cpu, wall) < 1 else
                                                 "compile pays in wall time only" if wall < 1 else
                                                 "compile does NOT pay on this machine")
                           + f", after a {comp['first_s']:.0f} s first call")
        else:
            why = f"did not finish in {timeout:.0f} s" if comp.get("timeout") else comp.get("error", "failed")
            t.add(label, backend, "-", "-", why, "-", "-", "-", "-")
            t.notes.append(f"{label}: compiled ({backend}) {why}: compile does NOT pay on this machine")
    return t, raw


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--backend", default="aot_eager", help="torch.compile backend (default aot_eager)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--timeout", type=float, default=300, help="seconds per measurement process (default 300)")
    p.add_argument("--only", default="train,act", help="comma-separated subset of train,act")
    p.add_argument("--trace-autograd", action="store_true",
                   help="torch._dynamo.config.trace_autograd_ops=True (autograd.grad in the graph)")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        spec = json.loads(a.worker)
        print(json.dumps(measure(spec["what"], spec["backend"], spec["threads"], spec["repeats"],
                                 spec.get("trace_autograd", False))))
        return
    info = machine_info(a.threads)
    t, _ = table(threads=a.threads, quick=a.quick, backend=a.backend, timeout=a.timeout,
                 what=tuple(a.only.split(",")), trace_autograd=a.trace_autograd)
    print(t.text())
    print(f"{info['cpu']}, {info['logical_cpus']} logical CPUs, torch {info['torch']}, load average "
          f"{info['loadavg_1_5_15']} at start, {machine_info(a.threads)['loadavg_1_5_15']} at end")


if __name__ == "__main__":
    main()
