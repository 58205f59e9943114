"""Whether a temporal U-Net can carry eps through its stages: each net is trained at the last diffusion step, where
x_k is all noise and eps is x_k itself, on white noise of a task's channel count, and its per-channel error reported.

    python studies/unet_capacity.py --out studies/results/unet_capacity
    python studies/unet_capacity.py --channels 17 --widths 32 --steps 300   # a quick look

A channel a net cannot pass shows an error near 1 (that of predicting 0). No dataset is read: this tests the
architecture alone (docs/studies.md, "The U-Net's full skip"). One JSON per (channels, width, full skip, seed)
under ``--out``, skipped on a rerun, and ``table.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from futuredd_agent import make_config
from futuredd_agent.nets import TemporalUnet
from pomdp_envs.cli import HelpFormatter, positive_int
from rl_common.io import write_json


def channel_errors(channels: int, width: int, full_skip: bool, *, steps: int, seed: int, batch: int = 64,
                   horizon: int | None = None, learning_rate: float | None = None) -> np.ndarray:
    """Per-channel MSE of eps at the last diffusion step, after ``steps`` of Adam on it (the cpu preset's horizon,
    step count and learning rate unless given)."""
    config = make_config("cpu")
    horizon = horizon or config.horizon
    torch.manual_seed(seed)
    net = TemporalUnet(channels, width, config.unet_mults, full_skip=full_skip)
    optimizer = torch.optim.Adam(net.parameters(), lr=learning_rate or config.learning_rate)
    last_step = config.diffusion_steps - 1

    def channel_mse(rows: int) -> torch.Tensor:
        x = torch.randn(rows, horizon, channels)
        eps = net(x, torch.full((rows,), last_step), torch.zeros(rows, 1), torch.ones(rows))
        return ((eps - x) ** 2).mean((0, 1))

    for _ in range(steps):
        optimizer.zero_grad()
        channel_mse(batch).mean().backward()
        optimizer.step()
    with torch.no_grad():
        return channel_mse(1024).numpy()


def run_name(channels: int, width: int, full_skip: bool, seed: int, steps: int) -> str:
    return f"c{channels}-w{width}-{'skip' if full_skip else 'noskip'}-s{seed}-{steps}"


def spread(values: list[float]) -> str:
    return f"{np.mean(values):.4f}" + (f" ± {np.std(values, ddof=1):.4f}" if len(values) > 1 else "")


def render(records: list[dict]) -> str:
    lines = ["| channels | width | full skip | Adam steps | mean error | worst channel | seeds |",
             "|---|---|---|---|---|---|---|"]
    cells: dict[tuple, list[dict]] = {}
    for r in records:
        cells.setdefault((r["channels"], r["width"], r["full_skip"], r["steps"]), []).append(r)
    for (channels, width, full_skip, steps), runs in sorted(cells.items()):
        means = [float(np.mean(r["errors"])) for r in runs]
        worst = [float(np.max(r["errors"])) for r in runs]
        skip = "yes" if full_skip else "no"
        lines.append(f"| {channels} | {width} | {skip} | {steps} | {spread(means)} | {spread(worst)} | {len(runs)} |")
    return "\n".join(lines) + "\n\nerror: eps MSE at the last diffusion step (mean over channels, and the worst one).\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--channels", type=int, nargs="+", default=[11, 17, 25],
                        help="Hopper's 11 observation dims, Walker2d's and HalfCheetah's 17, and 17 + FutureDD's z")
    parser.add_argument("--widths", type=int, nargs="+", default=[32, 64], help="unet_dim values")
    parser.add_argument("--skips", choices=["no", "yes"], nargs="+", default=["no", "yes"])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--threads", type=positive_int, default=1)
    parser.add_argument("--out", type=Path, default=Path("studies/results/unet_capacity"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    for channels in args.channels:
        for width in args.widths:
            for skip in args.skips:
                for seed in args.seeds:
                    path = args.out / f"{run_name(channels, width, skip == 'yes', seed, args.steps)}.json"
                    if path.exists():
                        continue
                    start = time.perf_counter()
                    errors = channel_errors(channels, width, skip == "yes", steps=args.steps, seed=seed)
                    write_json(path, {"channels": channels, "width": width, "full_skip": skip == "yes",
                                      "seed": seed, "steps": args.steps, "errors": errors.round(5).tolist(),
                                      "wall_time_s": time.perf_counter() - start})
                    print(f"{path.stem}: mean {errors.mean():.4f}, worst {errors.max():.4f}", flush=True)
    table = render([json.loads(p.read_text()) for p in sorted(args.out.glob("*.json"))])
    (args.out / "table.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
