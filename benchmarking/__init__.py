"""Evaluation and the benchmark: one harness scores every method, and a sweep
runs methods x datasets x seeds into per-run JSON files, a table and a plot."""

from benchmarking.harness import EvaluationResult, evaluate

__all__ = ["EvaluationResult", "evaluate"]
