"""The main job's pure parts: which recorded datasets it may reuse."""

from __future__ import annotations

import json
from pathlib import Path

from covgs_shared.demo import _dataset_ready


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


def _sleep(seconds: float, code: int = 0) -> list[str]:
    import sys

    return [sys.executable, "-c", f"import time, sys; time.sleep({seconds}); sys.exit({code})"]


def test_two_lanes_run_their_stages_at_once_and_time_each(tmp_path: Path) -> None:
    import time

    from covgs_shared.demo import Lanes, Stages

    st = Stages(tmp_path)
    t0 = time.monotonic()
    with Lanes() as lanes:
        beside = lanes.beside(st.run, "side", _sleep(1.0))
        st.run("main", _sleep(1.0))
        assert lanes.wait(beside) == 0
    wall = time.monotonic() - t0
    assert wall < 1.8, f"the two 1 s stages took {wall:.2f} s: not side by side"
    timing = {name: (start, sec) for name, start, sec in st.timing}
    assert set(timing) == {"side", "main"}
    for start, sec in timing.values():
        assert 0.0 <= start < 0.5 and 0.9 < sec < 1.7
    assert (tmp_path / "logs" / "side.log").exists()


def test_a_failed_stage_beside_raises_on_wait_and_drops_the_work_after_it(tmp_path: Path) -> None:
    import pytest
    from covgs_shared.demo import Lanes, Stages

    st = Stages(tmp_path)
    with pytest.raises(RuntimeError, match="failed with code 3"), Lanes() as lanes:
        failed = lanes.beside(st.run, "broken", _sleep(0.0, 3))
        later = lanes.beside(st.run, "slow", _sleep(1.0))
        later2 = lanes.beside(st.run, "never", _sleep(5.0))
        lanes.wait(failed)
    # the stage after the failure had started or was dropped; the last one never ran
    assert later2.cancelled()
    assert "never" not in {name for name, _, _ in st.timing}
    assert later.done()
