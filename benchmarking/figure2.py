"""The Figure-2 grid, the one place its methods, budgets and seeds are written down.

Seed-major, in one list that one sweep runs: a sweep cut off early has every cell with fewer seeds, and no
worker waits for a slower run of another group to finish before the next group starts.
"""

from __future__ import annotations

from collections.abc import Sequence

from benchmarking.runs import ONLINE, RunSpec
from offline_data.checkpoints import dataset_version

TASKS = ("Hopper", "HalfCheetah", "Walker2d")
KINDS = ("medium-replay", "medium", "medium-expert")
SEEDS = (0, 1, 2, 3, 4)
MASK = "D2"
EPISODES = 10
#: FutureDD, DD and FutureDD w/oR, at the `cpu` preset.
DIFFUSION = ("futuredd", "dd", "futuredd_wor")
DIFFUSION_STEPS = 10_000
#: The TD baselines at their own budget, which they need to converge.
BASELINES = ("td3bc", "bc")
BASELINE_STEPS = 100_000
#: TD3+BC and BC on the planners' history of 4 masked observations, at the baselines' budget, after each seed's
#: other offline runs: the grid without them keeps its order.
STACKED_BASELINES = ("td3bc_stack4", "bc_stack4")
#: DD on the full state: the upper reference of the POMDP gap, on the first FULL_STATE_SEEDS seeds.
FULL_STATE_MASK = "F"
FULL_STATE_SEEDS = 3
#: The online row: SAC on the masked env, after every offline run.
ONLINE_METHOD = "sac_online"
ONLINE_STEPS = 100_000


def figure2_specs(tasks: Sequence[str] = TASKS, seeds: Sequence[int] = SEEDS) -> list[RunSpec]:
    """Every run of the grid, for each seed: each task's diffusion runs, its baselines, then DD on the full
    state, and after every task's, the stacked baselines'; the online runs last. Each task's datasets are its
    current version."""
    versions = {task: dataset_version(task) for task in tasks}

    def runs(task, seed, methods, mask, steps):
        return [RunSpec(method, task, kind, mask, seed, steps, EPISODES, dataset_version=versions[task])
                for kind in KINDS for method in methods]

    offline = []
    for seed in seeds:
        for task in tasks:
            offline += runs(task, seed, DIFFUSION, MASK, DIFFUSION_STEPS)
            offline += runs(task, seed, BASELINES, MASK, BASELINE_STEPS)
            if seed < FULL_STATE_SEEDS:
                offline += runs(task, seed, ["dd"], FULL_STATE_MASK, DIFFUSION_STEPS)
        for task in tasks:
            offline += runs(task, seed, STACKED_BASELINES, MASK, BASELINE_STEPS)
    online = [RunSpec(ONLINE_METHOD, task, ONLINE, MASK, seed, ONLINE_STEPS, EPISODES)
              for seed in seeds for task in tasks]
    return offline + online
