"""How often the Connect Four opening heuristic makes the exact solver's decision.

Before ply ``exact_from_ply`` (default 10) the ESPER opponent and the optimal player decide
with a depth-limited search instead of an exact solve (``docs/connect_four.md``). This
script measures the price of that: it takes the positions *the data actually visit* before
ply 10 (decoded from a generated ``torchrl_lpt/connect-four-v0`` dataset: the agent's
positions, and the opponent's positions after each agent move), weighted by how often they
occur, solves a sample of them exactly, and reports per ply

* ``first-best``: the heuristic's column is the exact *first* best column (what the ESPER
  rule uses, also for "is the best column 6?");
* ``optimal``: the heuristic's column is one of the exact best columns (same score);
* ``outcome``: the heuristic's column keeps the game's outcome (win / draw / loss) -- in a
  lost position every column loses, and only the distance to the end differs;
* ``col-6 rule``: the heuristic and the exact solver agree on whether the best column is 6
  (whether the opponent's 0.2 deviation can fire).

    python benchmarks/c4_opening_check.py --root /tmp/c4 --per-ply 30 --plies 7 8 9

Each exact solve is cached (``~/.cache/torchrl_lpt/connect4``), so a rerun is fast. Exact
solves cost seconds at ply 8-9 and minutes below ply 7 on a CPU.
"""
from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np


def visited_positions(dataset, max_ply: int) -> dict[int, collections.Counter]:
    """``{ply: Counter((cur, mask))}`` of the positions before each move of either side, ply < ``max_ply``."""
    from torchrl_lpt.envs.connect_four import decode_observation
    from torchrl_lpt.envs.connect_four.solver import play_moves

    obs = dataset.data["observation"]
    act = dataset.data["action"].argmax(-1)
    out: dict[int, collections.Counter] = collections.defaultdict(collections.Counter)
    for i, length in enumerate(dataset.lengths.tolist()):
        agent, mask = decode_observation(obs[i, :length])
        for t in range(length):
            a, m = int(agent[t]), int(mask[t])
            ply = m.bit_count()
            if ply >= max_ply:
                break
            out[ply][(a, m)] += 1  # the agent to move
            ncur, nmask, _ = play_moves([int(act[i, t])], a, m)
            if nmask.bit_count() < max_ply and (t + 1 < length or not _finished(ncur, nmask)):
                out[ply + 1][(ncur, nmask)] += 1  # the opponent to move (ncur: its stones)
    return out


def _finished(cur: int, mask: int) -> bool:
    from torchrl_lpt.envs.connect_four.solver import has_four

    return bool(has_four(np.uint64(cur ^ mask))) or mask.bit_count() == 42


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="Minari root holding torchrl_lpt/connect-four-v0")
    p.add_argument("--plies", type=int, nargs="+", default=[7, 8, 9])
    p.add_argument("--per-ply", type=int, default=30, help="positions solved per ply (drawn by visit frequency)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/c4_opening_check.json")
    args = p.parse_args(argv)

    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.generators import connect_four as c4_data
    from torchrl_lpt.envs.connect_four.solver import ConnectFourSolver

    dataset = TrajectoryDataset.from_minari(c4_data.dataset_id(), root=args.root)
    positions = visited_positions(dataset, max(args.plies) + 1)
    solver = ConnectFourSolver()
    rng = np.random.default_rng(args.seed)
    rows = []
    for ply in args.plies:
        counter = positions.get(ply, collections.Counter())
        if not counter:
            continue
        keys = list(counter)
        weights = np.array([counter[k] for k in keys], float)
        n = min(args.per_ply, len(keys))
        picks = rng.choice(len(keys), size=n, replace=False, p=weights / weights.sum())
        first = optimal = rule = outcome = 0
        w_first = w_total = 0.0
        t0 = time.perf_counter()
        for j in picks:
            cur, mask = keys[j]
            exact = solver.column_scores(cur, mask).astype(int)
            heur = int(np.argmax(solver.heuristic_scores(cur, mask)))
            best = int(np.argmax(exact))
            first += heur == best
            optimal += exact[heur] == exact.max()
            rule += (heur == 6) == (best == 6)
            outcome += np.sign(exact[heur]) == np.sign(exact.max())
            w_first += counter[keys[j]] * (heur == best)
            w_total += counter[keys[j]]
        seconds = time.perf_counter() - t0
        rows.append({"ply": ply, "distinct_positions": len(keys), "visits": int(weights.sum()), "solved": n,
                     "first_best": first / n, "optimal": optimal / n, "outcome": outcome / n, "col6_rule": rule / n,
                     "first_best_visit_weighted": w_first / w_total, "seconds": seconds})
        r = rows[-1]
        print(f"ply {ply}: {r['distinct_positions']} distinct positions ({r['visits']} visits); {n} solved in "
              f"{seconds:.0f}s: first-best {r['first_best']:.0%}, optimal {r['optimal']:.0%}, outcome {r['outcome']:.0%}, "
              f"col-6 rule {r['col6_rule']:.0%}", flush=True)
    solver.save()
    print("\n| ply | distinct positions | visits | solved | first-best | optimal | outcome | col-6 rule | solve time |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['ply']} | {r['distinct_positions']} | {r['visits']} | {r['solved']} | {r['first_best']:.0%} | "
              f"{r['optimal']:.0%} | {r['outcome']:.0%} | {r['col6_rule']:.0%} | {r['seconds']:.0f} s |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "dataset_games": len(dataset)}, indent=2))
    return {"rows": rows}


if __name__ == "__main__":
    main()
