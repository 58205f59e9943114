"""Fit a finished FutureDD run's prior afresh on its frozen encoder, and evaluate it as a run of its own.

    python studies/refit_prior.py studies/results/latent_skip/walker2d-medium-D2/futuredd[...]/seed*.json \
        --set prior_history=3 --steps 3000 --out studies/results/prior_refit

Each run's saved agent (its JSON's ``model_dir``: run it with ``--save-agents``) keeps its encoder, U-Net and
inverse dynamics; a new prior with the ``--set`` fields (the prior's only: ``futuredd_agent.config.PRIOR_FIELDS``)
is fitted on the encoder's q for ``--steps`` steps (``FutureDD.refit_prior``), then played on the run's own
evaluation episodes. One JSON per run in ``--out``, in the benchmark's format, with ``refit_from``; a rerun skips
the runs already there. Compare with ``compare_runs.py``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from refit import refit_run

from pomdp_envs.cli import HelpFormatter, parse_overrides, positive_int
from rl_common.models import read_json


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="the finished runs' JSONs")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="the new prior's fields")
    parser.add_argument("--steps", type=int, default=3000, help="the refit's gradient steps")
    parser.add_argument("--out", default="studies/results/prior_refit", help="results directory (one JSON per run)")
    parser.add_argument("--save-agents", default=None, help="keep each refit agent under <folder>/<run id>")
    parser.add_argument("--root", default=None, help="Minari datasets root")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be at least 1; got {args.steps}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    overrides = parse_overrides(args.set)
    for path in args.runs:
        done = refit_run(read_json(path), args.out, args.steps, overrides, args.root, args.threads,
                         args.save_agents)
        print(f"{done['run_id']}: {done['scores']['mean_normalized']:.1f} (the source run: "
              f"{done['refit_from']['mean_normalized']:.1f}; refit {done['wall_time_s']['refit']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
