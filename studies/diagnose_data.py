"""What in a dataset makes it hard to plan in: its flipped episodes, and how much of [-1, 1] each observation
normalizer gives the bulk of each dim.

    python studies/diagnose_data.py --tasks HalfCheetah --kinds medium-replay medium expert medium-expert \
        --out studies/results/diagnose_data

An episode is *flipped* when the root's pitch (``qpos[1]`` of the planar walkers' observations, whose qpos
leaves out the root's x) passes ``--flip-angle`` radians at any step. A dim's *spread* under a normalizer is the
width of the central 90% of its upright steps' normalized values, as a share of the width of [-1, 1]: how much
of the diffusion model's range the usual values get. Both normalizers are fit on every observation, as
``FutureDD.learn`` fits them. Normalization is per dim, so a mask changes no kept dim's spread: the diagnosis
reads the full state, and the table's narrowest dim is the narrowest that ``--mask`` keeps. Prints a table and
writes one JSON per dataset under ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from futuredd_agent.data import OBS_NORMALIZERS, Episodes, episodes_from
from offline_data.checkpoints import dataset_version
from offline_data.collect import dataset_id
from pomdp_envs.cli import HelpFormatter
from pomdp_envs.masks import ObservationMask
from pomdp_envs.tasks import make_base_env
from rl_common.io import write_json

#: The root's pitch in the planar walkers' observations: qpos without the root's x starts with (z, pitch).
PITCH = "qpos[1]"
#: The central share of the upright steps that a spread measures.
BULK = 0.90


def flipped(episodes: Episodes, pitch: int, flip_angle: float) -> np.ndarray:
    """Per episode, whether its pitch passes ``flip_angle`` radians at any step."""
    return np.array([bool(np.any(np.abs(obs[:, pitch]) > flip_angle)) for obs in episodes.observations])


def spreads(observations: np.ndarray, upright: np.ndarray) -> dict[str, np.ndarray]:
    """Per normalizer kind, each dim's spread: the width of the central ``BULK`` of the upright rows'
    normalized values over the width of [-1, 1]."""
    tail = (1 - BULK) / 2
    out = {}
    for kind, normalizer in OBS_NORMALIZERS.items():
        normalized = normalizer.fit(observations).normalize(observations[upright])
        low, high = np.quantile(normalized, [tail, 1 - tail], axis=0)
        out[kind] = (high - low) / 2
    return out


def diagnose(episodes: Episodes, dim_names: list[str], flip_angle: float, kept: list[str] | None = None) -> dict:
    """The flipped episodes and every dim's spread under each normalizer, as one JSON-able record; ``kept``
    names the dims a mask keeps (default: all)."""
    pitch = dim_names.index(PITCH)
    is_flipped = flipped(episodes, pitch, flip_angle)
    observations = np.concatenate(episodes.observations)
    upright = np.abs(observations[:, pitch]) <= flip_angle
    by_kind = spreads(observations, upright)
    return {
        "episodes": len(episodes.observations),
        "flipped_episodes": int(is_flipped.sum()),
        "flip_angle": flip_angle,
        "upright_steps_share": float(upright.mean()),
        "pitch_dim": PITCH,
        "kept_dims": list(dim_names if kept is None else kept),
        "spread": {kind: dict(zip(dim_names, map(float, values), strict=True)) for kind, values in by_kind.items()},
    }


def table_row(name: str, record: dict) -> str:
    cells = [name, f"{record['flipped_episodes']} of {record['episodes']}"]
    for kind in OBS_NORMALIZERS:
        spread = record["spread"][kind]
        narrowest = min(record["kept_dims"], key=spread.get)
        cells += [f"{spread[PITCH]:.2f}", f"{spread[narrowest]:.2f} ({narrowest})"]
    return "| " + " | ".join(cells) + " |"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["HalfCheetah"], choices=["Hopper", "HalfCheetah", "Walker2d"])
    parser.add_argument("--kinds", nargs="+", default=["medium-replay", "medium", "expert", "medium-expert"])
    parser.add_argument("--dataset-version", type=int, default=None,
                        help="the datasets' version (default: each task's current one)")
    parser.add_argument("--mask", default="D2", help="pomdp_envs mask whose kept dims the table's narrowest is of")
    parser.add_argument("--flip-angle", type=float, default=2.0, help="radians of pitch past which a walker is flipped")
    parser.add_argument("--out", type=Path, default=None, help="write <dataset>.json here")
    args = parser.parse_args(argv)
    if not args.flip_angle > 0:
        parser.error(f"--flip-angle must be positive; got {args.flip_angle}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    header = ["dataset", "flipped episodes"]
    for kind in OBS_NORMALIZERS:
        header += [f"pitch spread, {kind}", f"narrowest dim, {kind}"]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header))
    for task in args.tasks:
        env, layout = make_base_env(task)
        env.close()
        names = layout.dim_names()
        kept = [names[i] for i in ObservationMask.resolve(args.mask, layout, task=task).kept]
        version = dataset_version(task) if args.dataset_version is None else args.dataset_version
        for kind in args.kinds:
            name = dataset_id(task, kind, version)
            record = {"dataset": name, **diagnose(episodes_from(name), names, args.flip_angle, kept)}
            print(table_row(name, record), flush=True)
            if args.out is not None:
                write_json(args.out / f"{name.replace('/', '_')}.json", record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
