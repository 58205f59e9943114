"""A finished run's saved agent with its prior fitted afresh (``FutureDD.refit_prior``), evaluated as a run.

Nothing but the prior reads the prior's fields, so a refit needs no retraining: the run's encoder, U-Net and
inverse dynamics stay, and a new prior is fitted on the frozen encoder. The refit run's spec is the source's with
the new prior fields and ``prior_refit_steps`` added to its config, so its run id says what it is and its preset
and overrides give the refit agent's config field for field; it meets the same evaluation episodes (the seed's).
Its JSON names the source run (``refit_from``); its ``train`` time is the source's plus the refit's, its
``train_losses`` the source's (whose ``kl_prior`` is the old prior's) and its ``refit_losses`` the new prior's.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from benchmarking.runs import DIFFUSION_METHODS, RunSpec, finished, run_record
from futuredd_agent.experimental import PRIOR_FIELDS, StudyConfig


def refit_spec(spec: RunSpec, steps: int, overrides: dict[str, Any]) -> RunSpec:
    """``spec`` with ``overrides`` (prior fields) and ``prior_refit_steps=steps`` appended to its config."""
    settable = set(PRIOR_FIELDS) - {"prior_refit_steps"}  # that one is the refit's steps
    wrong = set(overrides) - settable
    if wrong:
        raise ValueError(f"a refit sets only the prior's fields {sorted(settable)} (and its steps); "
                         f"got {sorted(wrong)}")
    already = (set(overrides) | {"prior_refit_steps"}) & set(spec.overrides())
    if already:
        raise ValueError(f"{spec.run_id} already sets {sorted(already)} in its config: refit a run without them")
    pairs = [f"{name}={json.dumps(value)}" for name, value in {**overrides, "prior_refit_steps": steps}.items()]
    return replace(spec, config=",".join(filter(None, [spec.config, *pairs])))


def refit_run(record: dict[str, Any], results_dir: str | Path, steps: int, overrides: dict[str, Any],
              datasets_root=None, torch_threads: int = 1, agents_dir: str | Path | None = None) -> dict[str, Any]:
    """Refit the prior of ``record``'s saved agent (its ``model_dir``), evaluate it, write and return the new
    run's JSON; a refit run already in ``results_dir`` is returned as it is. ``agents_dir``: keep the refit
    agent there, as ``<agents_dir>/<its run id>``."""
    import torch

    from benchmarking.harness import evaluate
    from benchmarking.methods import model_config
    from futuredd_agent.experimental import StudyFutureDD
    from offline_data.minari_write import minari_root
    from rl_common.io import write_json
    from rl_common.models import read_json

    spec = RunSpec(**record["spec"])
    if spec.method not in DIFFUSION_METHODS:
        raise ValueError(f"{spec.run_id} is a {spec.method} run: only FutureDD's runs have a prior to refit")
    new = refit_spec(spec, steps, overrides)
    if finished(new, results_dir):
        return read_json(new.result_path(results_dir))
    if not record.get("model_dir") or not Path(record["model_dir"]).is_dir():
        raise FileNotFoundError(f"{spec.run_id} kept no agent (model_dir {record.get('model_dir')!r}): rerun it "
                                f"with --save-agents to refit its prior")
    torch.set_num_threads(torch_threads)
    agent = StudyFutureDD.load(record["model_dir"])
    recorded = {**StudyConfig().to_dict(), **record["config"]}  # a field newer than the run had its default
    differ = sorted(name for name, value in model_config(agent).items() if recorded.get(name) != value)
    if differ:
        raise ValueError(f"the agent in {record['model_dir']} is not the one {spec.run_id} recorded (its config "
                         f"differs in {differ})")
    with minari_root(datasets_root):
        data = spec.load_dataset()
    sha256 = data.fingerprint()
    if sha256 != record["dataset"]["sha256"]:
        raise ValueError(f"{spec.dataset_id} here is not the data {spec.run_id} trained on (sha256 "
                         f"{sha256[:12]}, the run's {record['dataset']['sha256'][:12]}): collect it as "
                         f"that run's machine did")
    start = time.perf_counter()
    agent.refit_prior(data, steps=steps, prior_refit_steps=steps, **overrides)
    refitted = time.perf_counter()
    save_to = None if agents_dir is None else Path(agents_dir) / new.run_id
    if save_to is not None:
        agent.save(save_to)
    result = evaluate(agent, new.env_id, new.eval_episodes, seed=new.episode_seed, ref_scores=data,
                      max_episode_steps=new.max_episode_steps, env_kwargs=new.env_kwargs)
    end = time.perf_counter()
    source_train = record["wall_time_s"]["train"]
    wall = {"train": source_train + refitted - start, "evaluate": end - refitted,
            "total": source_train + end - start, "refit": refitted - start, "attempts": 1}
    out = run_record(new, agent, data, result, wall, model_dir=save_to, torch_threads=torch_threads)
    if record.get("train_losses"):  # the networks trained in the source run; a loaded agent has no losses
        out = {**out, "train_losses": record["train_losses"]}
    out["refit_from"] = {"run_id": spec.run_id, "git_commit": record.get("git_commit"),
                         "mean_normalized": record["scores"]["mean_normalized"]}
    write_json(new.result_path(results_dir), out)
    return out
