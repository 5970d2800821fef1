"""The benchmarks run on the default configuration and report their figures."""

from __future__ import annotations

import json
from pathlib import Path

from covgs_perception.learn.bench import growth_exponent, main, training_breakdown


def test_growth_exponent_of_a_power_law() -> None:
    ns = [50.0, 100.0, 200.0, 400.0]
    a = growth_exponent(ns, [3e-4 * n**1.5 for n in ns])
    assert a is not None and abs(a - 1.5) < 1e-9
    assert growth_exponent([200.0], [0.02]) is None  # one N has no slope
    assert growth_exponent([200.0, 200.0], [0.02, 0.03]) is None


def test_selection_bench_writes_a_row_per_n(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    assert main(["--n", "30", "60", "--repeats", "1", "--threads", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [r["n"] for r in res["rows"]] == [30, 60]
    assert all(r["n_found"] > 0 and r["fps"] > 0 and r["with_orb_ms"] > 0 for r in res["rows"])
    assert isinstance(res["exponent"], float)
    ex = res["run_time_extraction"]
    assert ex["keypoints"] > 0 and ex["run_keypoints"] == 800 and ex["extract_ms"] > 0
    assert main(["--n", "30", "--repeats", "1", "--threads", "1", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["exponent"] is None
    assert main(["--n", "30", "--members", "0"]) == 2


def test_trainingtraining_breakdown_reads_the_ensemble_or_the_single_run() -> None:
    ens = {"train_seconds": 900.0, "prep_seconds": 150.4, "member1/train_seconds": 371.6,
           "member0/train_seconds": 380.2, "member10/train_seconds": 1.0,
           "member0/data_seconds": 5.0}
    assert training_breakdown(ens) == "preparation 150 s; members 0: 380 s, 1: 372 s, 10: 1 s"
    assert training_breakdown({"train_seconds": 50.0, "data_seconds": 6.2}) == "data 6 s, steps 44 s"
    assert training_breakdown({"train_seconds": 50.0}).startswith("(no breakdown")
