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


def test_the_report_shows_the_mined_goal_and_the_labels(tmp_path):
    import json

    from covgs_shared.report import write_report

    labels = tmp_path / "labels.json"  # as `covgs eval labels --json` writes it
    labels.write_text(json.dumps({
        "hammers": {"B": {"frames": 128,
                          "pp_tool": {"frames": 0.781, "per_frame": 11.7, "right": 0.921},
                          "ll_tool": {"frames": 0.0, "per_frame": float("nan"),
                                      "right": float("nan")}}},
        "tracks": {},
        "goals": {"right": {"point_px": [341.4, 326.3], "direction": [-0.259, -0.966],
                            "point_off_px": 1.8, "direction_off_deg": 16.07}}}))
    text = write_report(tmp_path, None, [], [("train", 1.0)], labels=labels).read_text()
    assert "## Training labels" in text
    assert "| right | 1.8 px | 16.1 deg |" in text
    assert "| B | 128 | 78.1%, 92.1% right | none |" in text
    # the section comes before the timing, and a missing file leaves it out
    assert text.index("## Training labels") < text.index("## Timing")
    other = tmp_path / "other"
    other.mkdir()
    assert "Training labels" not in write_report(other, None, [], [], labels=other / "no.json"
                                                 ).read_text()
