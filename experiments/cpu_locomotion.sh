#!/usr/bin/env bash
# The Gym-MuJoCo table beyond hopper-medium-replay (issue #14) at the CPU budget of the hopper runs
# (docs/results.md, "Hopper medium-replay"): LPT / LPT-EI against final-return DT, return-to-go DT, BC and CQL, dense and
# delayed rewards, 5 seeds, on each locomotion dataset named (default: halfcheetah-medium-replay).
#
#   bash experiments/cpu_locomotion.sh [OUT] [STEPS] [DATASET ...]
#       defaults: runs/locomotion, 600, halfcheetah-medium-replay
#   bash experiments/cpu_locomotion.sh runs/probe 4 halfcheetah-medium-replay     # time it first
#
# Budget measured here (2 shared cores, --threads 1): the small profile trains at about 4 s per step on
# halfcheetah-medium-replay (every trajectory is 1000 steps), 3.2-3.3 s on walker2d-medium-replay,
# 1.0-1.8 s on hopper-medium-replay; one hopper seed with every baseline took about 31 min, so a
# halfcheetah or walker2d seed is about 45-50 min and the 5 seeds about 4 h. Resumable (--resume): run
# it again and finished seeds are kept (an interrupted seed resumes from its checkpoint).
# The datasets regenerate from the shipped SAC snapshots (docs/data.md).
set -euo pipefail
OUT=${1:-runs/locomotion}
STEPS=${2:-600}
shift $(( $# > 2 ? 2 : $# ))
DATASETS=("${@:-halfcheetah-medium-replay}")
for name in "${DATASETS[@]}"; do
    python -m torchrl_lpt.data generate "$name"
    python examples/lpt_d4rl.py --dataset "torchrl_lpt/$name-v0" --seeds 0 1 2 3 4 --steps "$STEPS" \
        --eval-episodes 10 --n-envs 5 --baseline dt --baseline dt-rtg --baseline bc --baseline cql \
        --rewards both --threads 1 --out "$OUT/$name" --resume --no-plots \
        lr=3e-4 dt.train_steps=$((STEPS * 5 / 3)) cql.train_steps=$((STEPS * 25 / 3))
    python experiments/aggregate.py "$OUT/$name" --paired LPT-EI --out "$OUT/$name/summary.md" \
        --plot "$OUT/$name/scores.png"
done
