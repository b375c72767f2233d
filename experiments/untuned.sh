#!/usr/bin/env bash
# The recommended LPT on data no one tuned on, at equal compute (issue #27, items 4-5).
#
#   bash experiments/untuned.sh [OUT] [STEPS] [DATASET ...]
#   (defaults: runs/untuned, 1000, the four datasets below; environment: SEEDS="0 1 2 3 4", EXTEND=3,
#   BASELINES: "dt dt-rtg bc" on the mazes, "dt dt-rtg bc cql iql" on locomotion, where the reward-based
#   ones (dt-rtg, cql, iql) learn from dense and delayed rewards, REWARDS=both)
#   The run of docs/results.md ("Data no one tuned on"), two jobs on 2 cores, the data made first (two jobs
#   must not generate the same dataset at once):
#   python -m torchrl_lpt.data generate maze2d-medium-stitch --steps 200000
#   SEEDS="0 1 2" EXTEND=1.25 BASELINES=dt bash experiments/untuned.sh runs/untuned 400 maze2d-medium-stitch &
#   SEEDS="3 4"   EXTEND=1.25 BASELINES=dt bash experiments/untuned.sh runs/untuned 400 maze2d-medium-stitch &
#
# No flag beyond the dataset and the budget: the presets' defaults (docs/results.md, "The recommended
# defaults"), the small CPU profile, the paper's planner. Per dataset: the data (D4RL's recipe, our
# generators), then experiments/equal_compute.py with LPT and the baselines, each baseline trained for 3x
# LPT's training CPU time (--extend 3: the curves show where they plateau), evaluated at 4 points along
# LPT's budget and beyond. A job run again with more BASELINES adds them to the finished seeds, at the
# budget their LPT rows recorded (LPT is not trained again).
#
# Budget, from the CPU seconds per LPT step measured here (1 thread): ~1.0 s on maze2d-umaze-stitch alone on
# the machine, 2.4 s on maze2d-medium-stitch (3 layers, 64-step context; two jobs on the 2 cores, before
# bucket_by_length), ~1.0-1.5 s on hopper medium-replay, 1.6-2.3 s on walker2d-medium-replay (two jobs; a
# seed at 300 steps took ~35 min of wall time with DT-final to 1.25x and the diagnostics), 2.0-2.5 s on
# halfcheetah-medium-replay (two jobs; ~27 min of wall time per seed at 300 steps, the same way). A seed takes LPT's budget B (STEPS x that), the three baselines 3 x 3B and the
# evaluations and plan diagnostics ~0.5B: ~10.5 B, i.e. ~3 h of CPU per seed at STEPS=1000 and 1 s per step and ~60 h for 5 seeds x 4 datasets on one core (maze2d-large, horizon
# 800 and 4 layers, more). Run one job per core (give each a disjoint --seeds list and the same OUT); a
# stopped job continues with the seeds it has not finished (--resume semantics of equal_compute.py).
set -euo pipefail
OUT=${1:-runs/untuned}
STEPS=${2:-1000}
shift $(( $# > 2 ? 2 : $# ))
DATASETS=("${@:-maze2d-medium-stitch maze2d-large walker2d-medium-replay halfcheetah-medium-replay}")
SEEDS=${SEEDS:-"0 1 2 3 4"}
EXTEND=${EXTEND:-3}                  # baselines' CPU time, in units of LPT's
for name in ${DATASETS[@]}; do
    case "$name" in
        maze2d-*) python -m torchrl_lpt.data generate "$name" --steps 200000; EPISODES=20; ENVS=10
                  ASKED=${BASELINES:-"dt dt-rtg bc"}; RW=${REWARDS:-dense} ;;
        *) python -m torchrl_lpt.data generate "$name"; EPISODES=10; ENVS=5
           ASKED=${BASELINES:-"dt dt-rtg bc cql iql"}; RW=${REWARDS:-both} ;;
    esac
    # --rewards matters only with a reward-based baseline (the example refuses it otherwise)
    case " $ASKED " in *" dt-rtg "*|*" cql "*|*" iql "*) ;; *) RW=dense ;; esac
    python experiments/equal_compute.py --dataset "torchrl_lpt/$name-v0" --steps "$STEPS" --points 4 \
        --extend "$EXTEND" --seeds $SEEDS --eval-episodes "$EPISODES" --n-envs "$ENVS" --out "$OUT/$name" \
        $(for b in $ASKED; do printf -- "--baseline %s " "$b"; done) --rewards "$RW"
done
