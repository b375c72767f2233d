#!/usr/bin/env bash
# The paper-sized maze2d-umaze run that the CPU cannot afford, for a CUDA machine.
#
#   bash experiments/gpu_umaze.sh [OUT] [STEPS] [MAZE]   (defaults: runs/gpu_umaze, 20000, maze2d-umaze)
#   bash experiments/gpu_umaze.sh runs/gpu_medium 20000 maze2d-medium   # the medium maze, same recipe
#
# D4RL's full 1M-step umaze recipe, the paper's umaze architecture (--profile paper: 1 layer,
# 8 heads, 128 wide, K=32, batch 500 trajectories, 15 Langevin steps from noise / 2 persistent),
# 5 seeds, LPT and LPT-EI against DT-final, DT-RTG and BC on the same trajectories, 50 episodes
# per seed. LPT trains on the GPU; the baselines and every evaluation run on the CPU.
# Budget: on 2 shared CPU cores the small profile took ~1 s per step with batches of 16 trajectories
# (measured, experiments/LOG.md); the paper profile's batches are 500 trajectories with 15 Langevin
# steps from noise, i.e. >30x the work per step (its CPU time per step was not measured here).
# The official code trained ~2000 epochs (30 h on an A100, paper appendix). Time one step first:
#   bash experiments/gpu_umaze.sh runs/probe 2
# Check the plan diagnostics printed after each seed: plan_gain_top > 0 is what the CPU runs lacked.
set -euo pipefail
OUT=${1:-runs/gpu_umaze}
STEPS=${2:-20000}
MAZE=${3:-maze2d-umaze}
python examples/lpt_d4rl.py --dataset "$MAZE" --dataset-steps 1000000 --profile paper --device cuda \
    --steps "$STEPS" --seeds 0 1 2 3 4 --eval-episodes 50 --n-envs 25 --threads 4 \
    --baseline dt --baseline dt-rtg --baseline bc --out "$OUT" --resume \
    dt.train_steps="$STEPS" bc.train_steps="$STEPS"
python experiments/aggregate.py "$OUT" --out "$OUT/summary.md"
