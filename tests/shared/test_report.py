"""The run report's tables from trial records."""

from __future__ import annotations

from covgs_shared.report import selection_during_trials


def test_selection_during_trials_has_a_row_per_method_with_an_error_source():
    records = [
        {"method": "covgs-il+uvs:m", "hammer": "A",
         "selection_right": {"point_to_point": 0.8, "line_to_line": 0.375}},
        {"method": "covgs-il+uvs:m", "hammer": "D", "selection_right": {"point_to_point": 1.0}},
        {"method": "trajectory-replay", "hammer": "A", "selection_right": {}},
    ]
    rows = selection_during_trials(records).splitlines()
    assert len(rows) == 3  # header, rule, one method
    cells = [c.strip() for c in rows[2].strip("|").split("|")]
    assert cells == ["covgs-il+uvs:m", "LL 38% / PP 80%", "", "", "PP 100%"]
    assert selection_during_trials(records[2:]) == ""


def test_the_report_states_the_trials_time_limit_and_the_selection_during_them(tmp_path):
    import json

    from covgs_shared.report import write_report

    trials = tmp_path / "trials.json"
    trials.write_text(json.dumps({"config": {"max_sim_time": 15.0}, "results": [
        {"method": "covgs-il+uvs:m", "hammer": "B", "cameras": "stereo", "trials": 2,
         "successes": 1, "success_rate": 0.5, "details": [],
         "selection_right": {"point_to_point": 0.5}},
        {"method": "covgs-il+uvs:m", "hammer": "C", "cameras": "stereo", "trials": 2,
         "successes": 0, "reached": 1, "success_rate": 0.0, "details": []}]}))
    text = write_report(tmp_path, None, [trials], [("trials", 1.0)]).read_text()
    assert "within 15 s of simulated time" in text
    # B's record predates the "reached" count; C's reached the nail once and left it
    assert "| covgs-il+uvs:m | stereo |  | 50% (1/2) | 0% (0/2, met 1) |  |" in text
    assert "| covgs-il+uvs:m |  | PP 50% |" in text
    assert (tmp_path / "report.html").exists()
