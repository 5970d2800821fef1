"""The selection benchmark runs on the default configuration and reports its figures."""

from __future__ import annotations

import json
from pathlib import Path

from covgs_perception.learn.bench import growth_exponent, main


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
