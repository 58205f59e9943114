"""Train SB3 SAC behaviour policies on full-state base envs, and export the
checkpoints that datasets are collected from.

    python scripts/train_behavior.py train --task Hopper --total-steps 1000000
    python scripts/train_behavior.py train --task Hopper --total-steps 1000000 --resume
    python scripts/train_behavior.py export --task Hopper
    python scripts/train_behavior.py table      # the shipped checkpoints: docs/datasets.md's table
    python scripts/train_behavior.py merge --task Hopper --rerun runs/behavior_fine   # denser early checkpoints
    python scripts/train_behavior.py export --task Hopper --out runs/behavior_dense --run-name dense1k \\
        --replay-every 5000   # a retrain that cannot be merged: shipped beside the earlier run
    python scripts/train_behavior.py export --task Walker2d --out runs/behavior_dense --run-name dense2k \\
        --keep-expert         # a rerun as far as medium: its medium and medium-replay, the shipped expert

``train`` writes actors, manifest.json and a resumable state under
runs/behavior/<task>/; ``export`` copies the actors that the datasets act with
(medium, expert, medium-replay), the run's manifest and the state without its
replay buffer into offline_data/checkpoints/<task>/ (or <task>/<run name>/) and
records the choice in its manifest.json.
``train --resume`` on a machine without runs/ continues from that shipped copy,
refilling the replay buffer with the current policy first.
"""

from __future__ import annotations

import argparse
import shutil
from dataclasses import asdict
from pathlib import Path

import torch

from offline_data.behavior import (
    SAC_KWARGS,
    CheckpointCallback,
    CheckpointRecord,
    load_training_state,
    make_sac,
    merge_rerun,
    read_manifest,
    refill_replay_buffer,
)
from offline_data.checkpoints import (
    SHIPPED_DIR,
    check_versions_unchanged,
    markdown_table,
    select_checkpoints,
    shipped_run_dir,
    task_selection,
    update_shipped_manifest,
)
from pomdp_envs.cli import HelpFormatter, positive_int
from rl_common.io import atomic_path, recover
from rl_common.logs import resumable_logger


def train(args) -> None:
    torch.set_num_threads(args.threads)
    run_dir = Path(args.out) / args.task
    resume_dir = recover(run_dir / "resume")  # a save cut off mid-swap leaves the previous version
    if run_dir.exists() and not args.resume and read_manifest(run_dir / "manifest.json"):
        raise SystemExit(f"{run_dir} already holds a run: pass --resume to continue it, or remove it")
    model = make_sac(args.task, args.seed)
    shipped = shipped_run_dir(args.task)
    if args.resume and not (resume_dir / "state.json").exists() and (shipped / "resume" / "state.json").exists():
        _seed_run_from_shipped(shipped, run_dir)  # a new machine: continue from the repository's copy
    if args.resume and (resume_dir / "state.json").exists():
        if not load_training_state(model, resume_dir):
            print(f"no replay buffer in {resume_dir}: refilling it with the current policy")
            refill_replay_buffer(model, SAC_KWARGS["learning_starts"], seed=args.seed + model.num_timesteps)
        print(f"resumed {args.task} at {model.num_timesteps} steps")
    model.set_logger(resumable_logger(run_dir / "logs", ["csv", "tensorboard"] if args.tensorboard else ["csv"],
                                      model.num_timesteps))
    callback = CheckpointCallback(args.task, run_dir, every=args.checkpoint_every, seed=args.seed)
    remaining = args.total_steps - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=callback, reset_num_timesteps=False, progress_bar=not args.no_progress)


def _seed_run_from_shipped(shipped: Path, run_dir: Path) -> None:
    (run_dir / "actors").mkdir(parents=True, exist_ok=True)
    for actor in shipped.glob("step_*.safetensors"):
        shutil.copyfile(actor, run_dir / "actors" / actor.name)
    shutil.copyfile(shipped / "run_manifest.json", run_dir / "manifest.json")
    shutil.copytree(shipped / "resume", run_dir / "resume", dirs_exist_ok=True)


def export(args) -> None:
    """Ship the actors that the datasets act with (a few hundred kB each), the run's manifest (every
    checkpoint's return) and its training state without the replay buffer, so that another machine can
    regenerate every dataset and resume training."""
    run_dir = Path(args.out) / args.task
    records = read_manifest(run_dir / "manifest.json")
    if not records:
        raise SystemExit(f"no checkpoints in {run_dir / 'manifest.json'}: train the run first, or give its --out")
    kept = CheckpointRecord(**task_selection(args.task)["expert"]) if args.keep_expert else None
    chosen = select_checkpoints(records, args.replay_every, expert=kept)
    prefix = "" if args.run_name is None else f"{args.run_name}/"  # the shipped files' path under <task>/
    dest = SHIPPED_DIR / args.task / prefix
    acting = [chosen["medium"], *chosen["medium_replay"], *([] if kept else [chosen["expert"]])]
    used = {r.steps: r for r in acting}.values()
    copies = {run_dir / r.file: dest / Path(r.file).name for r in used}
    copies[run_dir / "manifest.json"] = dest / "run_manifest.json"
    copies.update({run_dir / "resume" / name: dest / "resume" / name for name in ("parameters.safetensors",
                                                                                  "state.json")})
    missing = [str(source) for source in copies if not source.is_file()]
    if missing:  # before anything is copied: a half-export would mix two runs' files
        raise SystemExit(f"cannot export {args.task}: missing {missing[:5]} ({len(missing)} in all). A run seeded "
                         f"from the shipped copy has only the shipped actors: choose among them (the shipped "
                         f"--replay-every), or train the run again")
    check_versions_unchanged(args.task, {prefix + Path(r.file).name: run_dir / r.file for r in used})
    for source, target in copies.items():
        with atomic_path(target) as tmp:  # a shipped actor that a dataset version acts with is never half-written
            shutil.copyfile(source, tmp)
    update_shipped_manifest(args.task, chosen, args.run_name, keep_expert=args.keep_expert)
    print(f"exported {args.task} to {dest}: medium at {chosen['medium'].steps} steps "
          f"({chosen['medium'].return_mean:.0f}), expert at {chosen['expert'].steps} "
          f"({chosen['expert'].return_mean:.0f}), {len(chosen['medium_replay'])} medium-replay checkpoints")
    for name in ("medium", "expert"):
        print(f"  {name}: {asdict(chosen[name])}")


def merge(args) -> None:
    """Add a rerun's denser checkpoints (same seed, e.g. ``--checkpoint-every 5000 --total-steps 60000
    --out runs/behavior_fine``) to the run, so that medium can be chosen closer to a third of expert."""
    run_dir, shipped = Path(args.out) / args.task, shipped_run_dir(args.task)
    if not (run_dir / "manifest.json").exists() and (shipped / "run_manifest.json").exists():
        _seed_run_from_shipped(shipped, run_dir)  # a new machine: merge into the repository's copy of the run
    merged = merge_rerun(run_dir, Path(args.rerun) / args.task)
    print(f"{args.task}: {len(merged)} checkpoints; run export to ship them")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", formatter_class=HelpFormatter)
    t.add_argument("--task", required=True, help="a pomdp_envs base task: Hopper, Walker2d, HalfCheetah, ...")
    t.add_argument("--total-steps", type=int, default=1_000_000)
    t.add_argument("--checkpoint-every", type=int, default=20_000)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=positive_int, default=1, help="torch threads (run two envs at once with 1 each)")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--tensorboard", action="store_true")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--out", default="runs/behavior")
    e = sub.add_parser("export", formatter_class=HelpFormatter)
    e.add_argument("--task", required=True)
    e.add_argument("--out", default="runs/behavior")
    e.add_argument("--run-name", default=None,
                   help="ship under offline_data/checkpoints/<task>/<name>/: for a retrain whose checkpoints "
                        "differ from the shipped run's at the same steps")
    e.add_argument("--replay-every", type=int, default=None,
                   help="medium-replay acts with the checkpoints at multiples of this many env steps, and medium "
                        "(default: every checkpoint up to medium)")
    e.add_argument("--keep-expert", action="store_true",
                   help="keep the shipped expert and choose medium against a third of its return: for a rerun "
                        "that trained only as far as medium")
    m = sub.add_parser("merge", formatter_class=HelpFormatter,
                       help="add a same-seed rerun's denser checkpoints to the run")
    m.add_argument("--task", required=True)
    m.add_argument("--rerun", required=True, help="the rerun's --out")
    m.add_argument("--out", default="runs/behavior")
    sub.add_parser("table", formatter_class=HelpFormatter, help="print the shipped checkpoints as a markdown table")
    args = parser.parse_args(argv)
    {"train": train, "export": export, "merge": merge, "table": lambda _: print(markdown_table())}[args.command](args)


if __name__ == "__main__":
    main()
