"""``diagnose_latent.py`` reports of several agents as one table: per configuration, over its seeds, the range and
mean of each plan's errors and of KL(q || prior), so that the latent study's plan-error tables come from a project
script rather than a one-off aggregation.

    python studies/diagnostics_table.py studies/results/figure2_diagnostics/walker2d-medium-D2_*.json
    python studies/diagnostics_table.py studies/results/prior_refit/diagnostics/*.json --out table.md \
        --json summary.json

Reports group by what made them: the dataset, the env, its mask, the number of windows and the agent's whole
config (a field newer than a report takes its default). A file, or an agent (``model``), given twice is refused.
A group's label is its first report's file name without ``_seed<k>``.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from statistics import mean
from typing import Any

from futuredd_agent.experimental import StudyConfig
from pomdp_envs.cli import HelpFormatter
from rl_common.io import atomic_path, write_json

#: (key in the report's ``planning``, column label). "prior": the plan planning makes (z from the prior), whose
#: errors are ``planning``'s top-level ``plan_next_obs_mse`` and ``plan_action_mse``.
PLANS = (
    ("prior", "plan with the prior's z"),
    ("plan_with_encoder_z", "the encoder's z (oracle)"),
    ("plan_with_past_encoder_z", "the encoder's z from the past"),
)


def plan_errors(planning: dict[str, Any], key: str) -> tuple[float, float] | None:
    """(next-observation MSE, action MSE) of one plan of a report's ``planning``; None where it has no such plan."""
    if key == "prior":
        return planning["plan_next_obs_mse"], planning["plan_action_mse"]
    plan = planning.get(key)
    return None if plan is None else (plan["next_obs_mse"], plan["action_mse"])


def read_report(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        report = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not a readable diagnose_latent.py report: {error}") from error
    missing = [key for key in ("dataset", "env", "config", "planning") if key not in report]
    if missing:
        raise ValueError(f"{path} is not a diagnose_latent.py report: it lacks {missing}")
    return report


def group_reports(paths) -> dict[str, list[dict[str, Any]]]:
    """Reports by label, in the order their first file came. Two configs under one label are refused."""
    by_config: dict[str, tuple[str, list[dict[str, Any]]]] = {}
    seen: dict[Path, Path] = {}
    for path in paths:
        report = read_report(path)
        model = report.get("model")  # a trained-here report has none
        for made_by in filter(None, (Path(path).resolve(), model and Path(model).resolve())):  # a file or agent twice
            if made_by in seen:
                raise ValueError(f"{path} repeats {seen[made_by]} ({made_by}): each agent is one seed of a row")
            seen[made_by] = Path(path)
        config = {**StudyConfig().to_dict(), **report["config"]}  # a field newer than the report: its default
        key = json.dumps([report["dataset"], report["env"], report.get("mask"), report["planning"].get("n_windows"),
                          config], sort_keys=True)
        by_config.setdefault(key, (re.sub(r"_seed\d+$", "", Path(path).stem), []))[1].append(report)
    groups: dict[str, list[dict[str, Any]]] = {}
    for label, reports in by_config.values():
        if label in groups:
            raise ValueError(f"reports of two configs (or datasets or envs) are both named {label!r}_seed<k>: "
                             f"table them apart")
        groups[label] = reports
    return groups


def summarize(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """Per plan (where every report has it), min, max and mean of each error; KL(q || N(0, I)) (near 0: a collapsed
    z) and KL(q || prior) where there is a z."""
    summary: dict[str, Any] = {"n": len(reports), "plans": {}}
    for key, _ in PLANS:
        errors = [plan_errors(report["planning"], key) for report in reports]
        if any(error is None for error in errors):
            continue
        summary["plans"][key] = {
            name: {"min": min(values), "max": max(values), "mean": mean(values)}
            for name, values in (("next_obs_mse", [e[0] for e in errors]), ("action_mse", [e[1] for e in errors]))}
    if all("latent" in report for report in reports):  # DD's reports have no z
        for name in ("kl_standard", "kl_prior"):
            kls = [report["latent"][name] for report in reports]
            summary[name] = {"min": min(kls), "max": max(kls), "mean": mean(kls)}
    return summary


def format_stat(stat: dict[str, float] | None, digits: int = 3) -> str:
    if stat is None:
        return "–"
    return f"{stat['min']:.{digits}f}–{stat['max']:.{digits}f}, {stat['mean']:.{digits + 1}f}"


def markdown_table(groups: dict[str, list[dict[str, Any]]]) -> str:
    """One row per group: n, both KLs, and each plan's next-observation error (its action error in
    brackets), as range over seeds, then mean."""
    header = ["agents", "n", "KL(q ‖ N(0, I))", "KL(q ‖ prior)", *(label for _, label in PLANS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, reports in groups.items():
        summary = summarize(reports)
        cells = [f"`{label}`", str(summary["n"]), format_stat(summary.get("kl_standard")),
                 format_stat(summary.get("kl_prior"))]
        for key, _ in PLANS:
            plan = summary["plans"].get(key)
            cells.append("–" if plan is None else
                         f"{format_stat(plan['next_obs_mse'])} ({format_stat(plan['action_mse'])})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("reports", nargs="+", help="diagnose_latent.py --out files")
    parser.add_argument("--out", default=None, help="also write the markdown table here")
    parser.add_argument("--json", default=None, help="write each group's summary here")
    args = parser.parse_args(argv)
    groups = group_reports(args.reports)
    table = markdown_table(groups)
    print(table)
    if args.out:
        with atomic_path(args.out) as tmp:
            tmp.write_text(table + "\n")
    if args.json:
        write_json(Path(args.json), {label: summarize(reports) for label, reports in groups.items()})


if __name__ == "__main__":
    main()
