#!/usr/bin/env bash
# maze2d-medium and its stitching probe at the CPU budget of the umaze tables (docs/results.md), 5 seeds:
# the runs issue #10 asks for that this machine did not have the time for (about 2-2.5 h each here).
#
#   bash experiments/cpu_maze2d_medium.sh [OUT] [STEPS]      (defaults: runs/maze2d_medium, 1000)
#   bash experiments/cpu_maze2d_medium.sh runs/probe 2       # time it first
#
# Resumable (--resume): run it again after an interruption and finished seeds are kept.
# On a CUDA machine add  --device cuda  to LPT's line (evaluations and baselines stay on the CPU).
set -euo pipefail
OUT=${1:-runs/maze2d_medium}
STEPS=${2:-1000}
for name in maze2d-medium maze2d-medium-stitch; do
    python -m torchrl_lpt.data generate "$name" --steps 200000
    python examples/lpt_d4rl.py --dataset "torchrl_lpt/$name-v0" --steps "$STEPS" --target-return data_max \
        --eval-episodes 20 --n-envs 10 --seeds 0 1 2 3 4 --baseline dt --baseline dt-rtg --baseline bc \
        --out "$OUT/$name" --resume --no-plots \
        dt.train_steps="$STEPS" bc.train_steps=$((STEPS * 5))
    python experiments/aggregate.py "$OUT/$name" --paired LPT-EI --out "$OUT/$name/summary.md" \
        --plot "$OUT/$name/scores.png"
done
