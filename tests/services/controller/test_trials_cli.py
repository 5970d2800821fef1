"""``covgs eval trials`` end to end: router, lockstep sim, oracle and a controller per trial."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.conftest import covgs_cmd

pytest.importorskip("covgs_sim.service")


@pytest.mark.slow
def test_trials_with_the_oracle_report_success_per_hammer(tmp_path):
    out = tmp_path / "trials.json"
    # small images: the oracle reads truth, not pixels, and the renderer costs per pixel
    run = subprocess.run(
        covgs_cmd("eval", "trials", "--errors", "oracle", "--hammers", "B", "--trials", "1",
                  "--seed", "7", "--json", str(out), "--log-dir", str(tmp_path / "logs"),
                  "--sim-arg=--width=160", "--sim-arg=--height=120"),
        capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout + run.stderr
    data = json.loads(out.read_text())
    (res,) = data["results"]
    assert res["method"] == "uvs+oracle" and res["hammer"] == "B" and res["cameras"] == "stereo"
    assert res["trials"] == 1 and res["success_rate"] == 1.0
    (d,) = res["details"]
    assert d["success"] and d["phase"] == "CONVERGED"
    assert d["distance_m"] < d["radius_m"] and d["angle_deg"] < 10.0
    assert 0 < d["steps"] < 600 and d["sim_time"] == pytest.approx(d["steps"] * 0.1, abs=0.05)
    assert d["first_success_step"] is not None and d["first_success_step"] <= d["steps"]
