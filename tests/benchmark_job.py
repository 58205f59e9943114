"""scripts/benchmark.py with FutureDD's training checkpoint every ``CHECKPOINT_EVERY`` steps, for the test that
kills a sweep mid-training (at the product's interval, 1000 steps, a tiny run's only checkpoint is its last).

    python tests/benchmark_job.py BENCHMARK_ARGUMENTS...

The interval is set when this module is imported, and the sweep's spawned workers import it too: spawn imports the
parent's main module in each child (as ``__mp_main__``, without running the ``__main__`` block).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # agent_job, scripts_module

from agent_job import CHECKPOINT_EVERY  # noqa: E402
from scripts_module import load_script  # noqa: E402

from futuredd_agent import FutureDD  # noqa: E402

FutureDD.default_checkpoint_every = CHECKPOINT_EVERY

if __name__ == "__main__":
    sys.exit(load_script("scripts/benchmark.py").main(sys.argv[1:]))
