"""``covgs cache``: the preparation cache listed and pruned, on fake caches of real npz files,
and ``prepare_dataset`` marking the entry it uses."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from covgs_perception.learn import data
from covgs_perception.learn.cache_cli import main
from synth import SynthDataset

DAY = 86400.0
KEY = "v3-n48-p16-s2-d2-g4x3"


def _npz(path: Path, nbytes: int, mtime: float | None = None) -> int:
    np.savez(path, x=np.zeros(nbytes, np.uint8))
    if mtime is not None:
        os.utime(path, (mtime, mtime))
    return path.stat().st_size


def _entry(root: Path, dataset: str, key: str = KEY, videos: int = 2, lines: bool = True,
           nbytes: int = 20_000, age_days: float = 0.0) -> Path:
    """An entry of ``videos`` video files (and their line images), last used ``age_days`` ago."""
    folder = root / dataset / key
    folder.mkdir(parents=True, exist_ok=True)
    for ep in range(videos):
        _npz(folder / f"ep{ep:04d}_cam0.npz", nbytes)
        if lines:
            _npz(folder / f"ep{ep:04d}_cam0.lines.npz", nbytes)
    t = time.time() - age_days * DAY
    os.utime(folder, (t, t))
    return folder


def _size(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.iterdir())


def _list(root: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    capsys.readouterr()
    assert main(["list", "--cache-dir", str(root), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_list_gives_each_entry_its_size_videos_and_last_use_and_the_total(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "cache"
    a = _entry(root, "a" * 64, videos=3, age_days=2)
    b = _entry(root, "b" * 64, videos=1, lines=False, age_days=10)
    c = _entry(root, "a" * 64, key="v3-n96-p16-s2-d2", videos=2, age_days=0)
    _npz(c / "ep0002_cam0.tmp.npz", 500)  # a write in progress: bytes, but no video
    d = _list(root, capsys)
    assert d["root"] == str(root)
    rows = d["entries"]
    assert [r["path"] for r in rows] == [str(c), str(a), str(b)]  # the most recently used first
    assert [r["videos"] for r in rows] == [2, 3, 1]
    assert [r["bytes"] for r in rows] == [_size(c), _size(a), _size(b)]
    assert rows[1]["dataset"] == "a" * 64 and rows[1]["key"] == KEY
    assert rows[1]["mb"] == round(_size(a) / 1e6, 1)
    used = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(b.stat().st_mtime))
    assert rows[2]["last_used"] == used
    assert d["total"] == {"entries": 3, "videos": 6, "bytes": _size(a) + _size(b) + _size(c),
                          "mb": round((_size(a) + _size(b) + _size(c)) / 1e6, 1)}

    assert main(["list", "--cache-dir", str(root)]) == 0
    text = capsys.readouterr().out
    assert KEY in text and "a" * 12 in text and used in text
    assert "total: 3 entries, 6 videos" in text


def test_list_of_a_missing_or_empty_cache_says_so(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COVGS_CACHE", str(tmp_path / "none"))
    assert main(["list"]) == 0  # the root from $COVGS_CACHE
    assert f"no cache at {tmp_path / 'none'}" in capsys.readouterr().out
    (tmp_path / "empty").mkdir()
    assert main(["list", "--cache-dir", str(tmp_path / "empty")]) == 0
    assert "is empty" in capsys.readouterr().out
    d = _list(tmp_path / "empty", capsys)
    assert d["entries"] == [] and d["total"]["bytes"] == 0
    assert main(["prune", "--cache-dir", str(tmp_path / "none"), "--all"]) == 0
    assert "nothing to prune" in capsys.readouterr().out
    assert not (tmp_path / "none").exists()


def test_prune_older_than_removes_exactly_the_entries_unused_for_that_long(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "cache"
    old = _entry(root, "a" * 64, age_days=40)
    old2 = _entry(root, "b" * 64, age_days=31)
    recent = _entry(root, "b" * 64, key="v3-n96-p16-s2-d2", age_days=29)
    new = _entry(root, "c" * 64, age_days=0)
    freed = _size(old) + _size(old2)
    assert main(["prune", "--cache-dir", str(root), "--older-than", "30"]) == 0
    out = capsys.readouterr().out
    assert not old.exists() and not old2.exists() and recent.exists() and new.exists()
    assert not (root / ("a" * 64)).exists()  # the dataset folder left empty goes too
    assert (root / ("b" * 64)).exists()
    assert f"freed {freed / 1e6:.1f} MB (2 entries" in out and "2 entries kept" in out
    assert out.count("removed ") == 2 and f"{'a' * 12}/{KEY}" in out


def test_prune_max_gb_keeps_the_most_recently_used_within_the_budget(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "cache"
    # four entries of ~0.1 MB each, used 1..4 days ago
    entries = [_entry(root, f"{i}" * 64, nbytes=50_000, age_days=i + 1) for i in range(4)]
    sizes = [_size(e) for e in entries]
    budget_gb = (sizes[0] + sizes[1] + 1000) / 1e9  # room for two and a bit
    assert main(["prune", "--cache-dir", str(root), "--max-gb", f"{budget_gb:.9f}"]) == 0
    assert [e.exists() for e in entries] == [True, True, False, False]
    assert sum(_size(e) for e in entries[:2]) <= budget_gb * 1e9
    capsys.readouterr()
    assert main(["prune", "--cache-dir", str(root), "--max-gb", "1"]) == 0  # within: nothing
    assert all(e.exists() for e in entries[:2])
    assert "freed 0.0 MB (0 entries" in capsys.readouterr().out
    assert main(["prune", "--cache-dir", str(root), "--max-gb", "0"]) == 0
    assert list(root.iterdir()) == []


def test_dry_run_removes_nothing_and_all_empties_the_cache(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "cache"
    a = _entry(root, "a" * 64, age_days=50)
    b = _entry(root, "b" * 64, age_days=1)
    stale = _npz(b / "ep0005_cam0.tmp.npz", 3000, mtime=time.time() - 7200)
    before = {p: p.stat().st_size for p in root.rglob("*")}
    for sel in (["--all"], ["--older-than", "0"], ["--max-gb", "0"]):
        assert main(["prune", "--cache-dir", str(root), *sel, "--dry-run"]) == 0
        out = capsys.readouterr().out
        assert "would remove" in out and "would free" in out and "removed" not in out
        assert {p: p.stat().st_size for p in root.rglob("*")} == before
    assert main(["prune", "--cache-dir", str(root), "--all", "--dry-run"]) == 0
    assert f"would free {(_size(a) + _size(b)) / 1e6:.1f} MB" in capsys.readouterr().out
    assert _size(b) > stale
    assert main(["prune", "--cache-dir", str(root), "--all"]) == 0
    assert root.is_dir() and list(root.iterdir()) == []  # the root itself stays
    assert "freed" in capsys.readouterr().out


def test_prune_always_removes_stale_temporary_files_and_only_those(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "cache"
    e = _entry(root, "a" * 64, age_days=1)
    stale = e / "ep0007_cam0.tmp.npz"
    stale_lines = e / "ep0007_cam0.lines.tmp.npz"
    fresh = e / "ep0008_cam0.tmp.npz"  # a training may be writing it now
    n = _npz(stale, 4000, mtime=time.time() - 2 * 3600)
    n += _npz(stale_lines, 4000, mtime=time.time() - 2 * 3600)
    _npz(fresh, 4000, mtime=time.time() - 60)
    assert main(["prune", "--cache-dir", str(root), "--older-than", "30", "--dry-run"]) == 0
    assert stale.exists() and "would remove stale" in capsys.readouterr().out
    assert main(["prune", "--cache-dir", str(root), "--older-than", "30"]) == 0
    out = capsys.readouterr().out
    assert not stale.exists() and not stale_lines.exists() and fresh.exists()
    assert (e / "ep0000_cam0.npz").exists() and (e / "ep0001_cam0.lines.npz").exists()
    assert f"freed {n / 1e6:.1f} MB (0 entries, 2 stale temporary files)" in out


@pytest.mark.parametrize("args, flag", [
    (["--older-than", "-1"], "--older-than"),
    (["--older-than", "soon"], "--older-than"),
    (["--max-gb", "-0.5"], "--max-gb"),
    (["--max-gb", "nan"], "--max-gb"),
    (["--max-gb", "lots"], "--max-gb"),
    ([], "--older-than"),  # no selector: the message names the three
    (["--all", "--max-gb", "1"], "--max-gb"),  # two selectors
])
def test_bad_prune_flags_are_argparse_errors_naming_the_flag(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], flag: str) -> None:
    root = tmp_path / "cache"
    e = _entry(root, "a" * 64, age_days=100)
    with pytest.raises(SystemExit) as exc:
        main(["prune", "--cache-dir", str(root), *args])
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err
    assert e.exists()


@pytest.mark.parametrize("intruder", [
    "notes.txt",  # a file at the top level
    "a" * 64 + "/readme.md",  # a file where a prep key folder belongs
    "a" * 64 + f"/{KEY}/thesis.pdf",  # a file of another name in an entry
    "a" * 64 + f"/{KEY}/sub/ep0000_cam0.npz",  # a folder in an entry
])
def test_a_folder_that_is_not_a_cache_is_refused_and_left_intact(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], intruder: str) -> None:
    root = tmp_path / "home"
    _entry(root, "a" * 64, age_days=100)
    (root / intruder).parent.mkdir(parents=True, exist_ok=True)
    (root / intruder).write_text("mine")
    before = sorted(root.rglob("*"))
    for cmd in (["prune", "--all"], ["prune", "--older-than", "1"], ["list"]):
        assert main([cmd[0], "--cache-dir", str(root), *cmd[1:]]) == 2
        err = capsys.readouterr().err
        assert "does not look like a covgs preparation cache" in err and str(root) in err
    assert sorted(root.rglob("*")) == before
    assert (root / intruder).read_text() == "mine"


def test_a_symbolic_link_in_the_cache_is_refused_and_its_target_kept(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    target = elsewhere / "ep0000_cam0.npz"
    _npz(target, 100)
    root = tmp_path / "cache"
    e = _entry(root, "a" * 64, age_days=100)
    (e / "ep0009_cam0.npz").symlink_to(target)
    assert main(["prune", "--cache-dir", str(root), "--all"]) == 2
    assert target.exists() and e.exists()
    assert "does not look like" in capsys.readouterr().err


def test_a_file_as_the_root_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "cache"
    f.write_text("x")
    assert main(["prune", "--cache-dir", str(f), "--all"]) == 2
    assert f.read_text() == "x" and "is not a folder" in capsys.readouterr().err


def test_prepare_dataset_marks_its_entry_used_and_list_reads_a_real_entry(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    od = data.open_dataset(SynthDataset("A", 1, length=6, seed=3))
    cfg = data.PrepConfig(16, 8, 2, 2, None)
    cache = tmp_path / "cache"
    data.prepare_dataset(od, 0, cfg, cache)
    folder = cache / od.hash / cfg.key()
    old = time.time() - 60 * DAY
    os.utime(folder, (old, old))
    start = time.time()
    data.prepare_dataset(od, 0, cfg, cache)  # all read from the cache: nothing written
    assert folder.stat().st_mtime >= start - 1
    d = _list(cache, capsys)
    assert [(r["dataset"], r["key"], r["videos"]) for r in d["entries"]] == [
        (od.hash, cfg.key(), 1)]
    assert d["entries"][0]["bytes"] == _size(folder)
    assert main(["prune", "--cache-dir", str(cache), "--older-than", "30"]) == 0
    assert folder.exists()  # used just now, though made long ago
