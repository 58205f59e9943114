#!/usr/bin/env bash
# Issue 12's Figure-2 sweep: Hopper, HalfCheetah and Walker2d x medium-replay, medium and medium-expert.
#
#   nohup scripts/figure2_sweep.sh > figure2.log 2>&1 &     # rerun the same line to resume after any interruption
#
# Seed-major, so that a sweep cut off early has every cell with fewer seeds: for each seed and task, the
# diffusion methods at 10k gradient steps (DDPM, all K steps: no faster sampler cost <= 2 points for both
# methods in the sampler study), TD3+BC and BC at their own 100k, and for seeds 0-2 DD on the full state (mask F),
# the reference the POMDP gap is measured against; then online SAC on the masked env, 100k env steps.
# benchmark.py skips finished runs and resumes a cut-off one from its checkpoint. Each call reads its task's
# current dataset version and collects missing datasets first. OUT, AGENTS, TASKS, SEEDS and WORKERS override
# the defaults.
set -uo pipefail  # a failed run is reported by its call, and the sweep goes on
cd "$(dirname "$0")/.."
OUT=${OUT:-results/figure2}
AGENTS=${AGENTS:-runs/figure2/agents}
TASKS=${TASKS:-"Hopper HalfCheetah Walker2d"}
SEEDS=${SEEDS:-"0 1 2 3 4"}
WORKERS=${WORKERS:-2}
run() {
    python scripts/benchmark.py --kinds medium-replay medium medium-expert --episodes 10 --out "$OUT" \
        --save-agents "$AGENTS" --collect-missing --workers "$WORKERS" --threads 1 --no-progress "$@"
}
for seed in $SEEDS; do
    for task in $TASKS; do
        run --tasks "$task" --seeds "$seed" --mask D2 --methods futuredd dd futuredd_wor --steps 10000
        run --tasks "$task" --seeds "$seed" --mask D2 --methods td3bc bc --steps 100000
        if [ "$seed" -lt 3 ]; then
            run --tasks "$task" --seeds "$seed" --mask F --methods dd --steps 10000
        fi
    done
done
for seed in $SEEDS; do
    run --tasks $TASKS --seeds "$seed" --mask D2 --methods sac_online --online-steps 100000
done
