"""benchmarking.report: a cell of one seed shows n=1, not a std of 0."""

from benchmarking.report import markdown_table
from benchmarking.runs import ONLINE, RunSpec


def _record(method, kind, seed, score):
    return {"spec": RunSpec(method, "Hopper", kind, "D2", seed, steps=1).__dict__,
            "scores": {"mean_normalized": score}}


def test_a_single_seed_cell_shows_n_1_and_the_note_says_so():
    records = [_record("dd", "medium", 0, 10.0), _record("dd", "medium", 1, 20.0),
               _record("sac_online", ONLINE, 0, 9.72)]
    lines = markdown_table(records).splitlines()
    assert lines[2] == "| hopper-medium (D2) | **15.0 ± 5.0** | – |"
    assert lines[3] == "| hopper-online (D2) | – | **9.7 (n=1)** |"
    assert "mean ± std over 1/2 seeds (n=1: a single seed, no std)" in lines[-1]
