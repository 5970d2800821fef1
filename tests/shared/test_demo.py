"""The main job's parts: which recorded datasets it may reuse, its stages, and the work it
runs beside the training."""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import pytest
from covgs_shared.demo import Stages, _dataset_ready, run_beside


def _info(path: Path, episodes: int, **made: object) -> Path:
    (path / "meta").mkdir(parents=True)
    (path / "meta" / "info.json").write_text(json.dumps(
        {"total_episodes": episodes, "covgs": {"info": dict(made)}}))
    return path


def test_a_dataset_is_reused_only_when_recorded_as_asked(tmp_path: Path) -> None:
    varied = _info(tmp_path / "varied", 10, vary_demonstrator=True)
    plain = _info(tmp_path / "plain", 10, vary_demonstrator=False)
    old = _info(tmp_path / "old", 10)  # recorded before the flag was written down
    assert _dataset_ready(varied, 10, vary_demonstrator=True)
    assert not _dataset_ready(varied, 9, vary_demonstrator=True)  # other episode count
    assert not _dataset_ready(plain, 10, vary_demonstrator=True)
    assert not _dataset_ready(old, 10, vary_demonstrator=True)
    assert _dataset_ready(plain, 10)  # nothing asked of the recording
    assert not _dataset_ready(tmp_path / "missing", 10)
    (tmp_path / "broken" / "meta").mkdir(parents=True)
    (tmp_path / "broken" / "meta" / "info.json").write_text("{not json")
    assert not _dataset_ready(tmp_path / "broken", 10)


def test_a_stage_runs_a_real_process_and_times_it_with_its_mark(tmp_path: Path) -> None:
    st = Stages(tmp_path)
    side = st.beside(" (beside train)")
    assert side.run("ok", [sys.executable, "-c", "print('hi')"]) == 0
    assert (tmp_path / "logs" / "ok.log").read_text().strip() == "hi"
    assert st.run("fails", [sys.executable, "-c", "raise SystemExit(3)"], check=False) == 3
    with pytest.raises(RuntimeError, match="fails-too failed with code 4"):
        st.run("fails-too", [sys.executable, "-c", "raise SystemExit(4)"])
    # one timing list, the side's rows marked
    assert [n for n, _ in st.timing] == ["ok (beside train)", "fails", "fails-too"]


def test_work_beside_hands_back_its_result_or_its_error(tmp_path: Path) -> None:
    st = Stages(tmp_path)
    with run_beside(st, lambda: 41 + 1) as ok:
        assert ok.result() == 42

    def boom() -> int:
        raise RuntimeError("record-eval-A failed")

    with run_beside(st, boom) as bad, pytest.raises(RuntimeError, match="record-eval-A failed"):
        bad.result()
    assert not st.stopped.is_set()  # the error was the side's, handled by the main line


def test_an_error_in_the_main_line_stops_the_stages_beside_it(tmp_path: Path) -> None:
    st = Stages(tmp_path)
    started = threading.Event()
    ran: list[int] = []

    def side() -> None:
        started.set()
        st.stopped.wait(10)  # a stage of its own still running when the main line fails
        ran.append(st.run("after", [sys.executable, "-c", "pass"]))

    with pytest.raises(ValueError, match="training failed"), run_beside(st, side) as b:
        started.wait(10)
        raise ValueError("training failed")
    assert st.stopped.is_set() and ran == []  # the next stage did not start
    with pytest.raises(RuntimeError, match="after not started: the run has stopped"):
        b.result()
