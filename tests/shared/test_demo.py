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
