#!/usr/bin/env bash
# Hopper medium-replay at the paper's size, for a CUDA machine: the run the CPU cannot afford.
#
#   bash experiments/gpu_hopper.sh [OUT] [STEPS]       (defaults: runs/gpu_hopper, 20000)
#
# Data: our hopper-medium-replay (the shipped SAC snapshots re-enacted up to the medium policy,
# 115k steps, docs/data.md; D4RL's is 402k steps of SAC's real replay buffer). Model: --profile paper
# (the appendix's Gym-locomotion table: 3 layers, 1 head, 128 wide, K=64, batch 500 trajectories,
# 15 Langevin steps from noise / 2 persistent). 5 seeds; LPT and LPT-EI against final-return DT,
# return-to-go DT, BC and CQL on the same trajectories, the reward-based ones on dense and on delayed
# rewards (--rewards both); 50 episodes per seed. LPT trains on the GPU; baselines and evaluations on CPU.
# Budget: on 2 shared CPU cores the small profile (batch 16) took ~1.1 s per step (experiments/LOG.md);
# the paper profile is ~30x the tokens per step. Time it first:  bash experiments/gpu_hopper.sh runs/probe 2
# The plan diagnostics after each seed say whether planning reaches the best trajectories'
# behaviour (plan_gain_top > 0), which the CPU runs lacked. The recommended defaults (docs/results.md, "The
# recommended defaults": return_sigma=0.1 of the official scale among them) need no flag. If a batch of 500
# does not fit the GPU: langevin_chunk=100 activation_checkpoint=True (the same maths, docs/performance.md, "Memory").
set -euo pipefail
OUT=${1:-runs/gpu_hopper}
STEPS=${2:-20000}
python -m torchrl_lpt.data generate hopper-medium-replay
python examples/lpt_d4rl.py --dataset torchrl_lpt/hopper-medium-replay-v0 --profile paper --device cuda \
    --steps "$STEPS" --seeds 0 1 2 3 4 --eval-episodes 50 --n-envs 25 --threads 4 \
    --baseline dt --baseline dt-rtg --baseline bc --baseline cql --rewards both --out "$OUT" --resume \
    dt.train_steps="$STEPS" bc.train_steps="$STEPS" cql.train_steps=$((STEPS * 10))
python experiments/aggregate.py "$OUT" --out "$OUT/summary.md"
