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
