"""``covgs cache``: the training preparation cache listed, and pruned.

``covgs cache list [--json]`` prints one row per entry (a dataset's preparation with one set of
preparation settings, ``<root>/<dataset hash>/<prep key>/``): its size, its number of videos and
when a training last used it, and the total. ``covgs cache prune (--older-than DAYS | --max-gb
GB | --all) [--dry-run]`` removes whole entries: those not used for DAYS days, the least
recently used until the cache holds at most GB, or all of them; and, always, the temporary
files a crashed training left. The root is ``--cache-dir``, else ``$COVGS_CACHE``, else
``~/.cache/covgs/learn``. Pruning is safe between runs: a training prepares again what it
misses.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import stat
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

#: the only files an entry holds (``prepare_dataset``'s videos and line images, ``_save``'s
#: temporary files): a folder with anything else is not ours to delete
CACHE_FILE = re.compile(r"ep\d{4}_.+\.npz")
TMP_SUFFIX = ".tmp.npz"
#: a temporary file this old is a crashed write's leftover, not one a training is writing now
STALE_TMP_S = 3600.0
MB = 1e6
GB = 1e9


class NotACache(ValueError):
    """The folder holds something a covgs preparation cache does not."""


@dataclass(frozen=True)
class CacheFile:
    path: Path
    size: int
    mtime: float

    @property
    def is_tmp(self) -> bool:
        return self.path.name.endswith(TMP_SUFFIX)

    @property
    def is_video(self) -> bool:
        return not self.is_tmp and not self.path.name.endswith(".lines.npz")


@dataclass(frozen=True)
class Entry:
    """One ``<dataset hash>/<prep key>`` folder."""

    path: Path
    files: tuple[CacheFile, ...]
    last_used: float  # the folder's mtime: prepare_dataset touches it

    @property
    def dataset(self) -> str:
        return self.path.parent.name

    @property
    def key(self) -> str:
        return self.path.name

    @property
    def size(self) -> int:
        return sum(f.size for f in self.files)

    @property
    def videos(self) -> int:
        return sum(f.is_video for f in self.files)


@dataclass(frozen=True)
class Plan:
    """What ``prune`` removes: whole entries, and stale temporary files of the entries kept."""

    entries: list[Entry]
    stale: list[CacheFile]

    @property
    def freed(self) -> int:
        return sum(e.size for e in self.entries) + sum(f.size for f in self.stale)


def _children(folder: Path) -> list[os.DirEntry[str]]:
    with os.scandir(folder) as it:
        return sorted(it, key=lambda d: d.name)


def scan(root: Path) -> list[Entry]:
    """The entries under ``root``, oldest use first; [] if there is no such folder. Raises
    NotACache at the first thing that is not of the layout: a symbolic link, a file where a
    folder belongs, a folder or a file of another name inside an entry."""
    if not os.path.lexists(root):
        return []
    if not root.is_dir():
        raise NotACache(f"{root} is not a folder")
    entries: list[Entry] = []
    for h in _children(root):
        if not h.is_dir(follow_symlinks=False):
            raise NotACache(f"{h.path}: a cache holds only <dataset hash> folders at its top")
        for k in _children(Path(h.path)):
            if not k.is_dir(follow_symlinks=False):
                raise NotACache(f"{k.path}: a dataset's folder holds only <prep key> folders")
            files = []
            for f in _children(Path(k.path)):
                if not (f.is_file(follow_symlinks=False) and CACHE_FILE.fullmatch(f.name)):
                    raise NotACache(f"{f.path}: not a file of a preparation (ep0000_*.npz)")
                st = f.stat(follow_symlinks=False)
                files.append(CacheFile(Path(f.path), st.st_size, st.st_mtime))
            mtime = k.stat(follow_symlinks=False).st_mtime
            entries.append(Entry(Path(k.path), tuple(files), mtime))
    return sorted(entries, key=lambda e: e.last_used)


def plan_prune(entries: list[Entry], *, now: float, older_than_days: float | None = None,
               max_bytes: float | None = None, everything: bool = False) -> Plan:
    """The entries one selector picks (``entries`` oldest use first, as ``scan`` gives them)
    and the stale temporary files of the others."""
    if everything:
        chosen = list(entries)
    elif older_than_days is not None:
        chosen = [e for e in entries if now - e.last_used > older_than_days * 86400.0]
    elif max_bytes is not None:
        chosen = []
        # what the kept entries hold once their stale temporary files are gone too
        total = sum(f.size for e in entries for f in e.files if not _stale(f, now))
        for e in entries:
            if total <= max_bytes:
                break
            chosen.append(e)
            total -= sum(f.size for f in e.files if not _stale(f, now))
    else:
        raise ValueError("give one of older_than_days, max_bytes, everything")
    gone = {e.path for e in chosen}
    stale = [f for e in entries if e.path not in gone for f in e.files if _stale(f, now)]
    return Plan(chosen, stale)


def _stale(f: CacheFile, now: float) -> bool:
    return f.is_tmp and now - f.mtime > STALE_TMP_S


def _inside(path: Path, root: Path) -> bool:
    return path.resolve().is_relative_to(root.resolve()) and path.resolve() != root.resolve()


def apply(plan: Plan, root: Path, warn: Callable[[str], None]) -> int:
    """Removes what ``plan`` names, file by file (a folder only once it is empty, so that a
    file that appeared since the scan stays), then the empty dataset folders. Returns the bytes
    freed."""
    freed = 0

    def unlink(f: CacheFile) -> None:
        nonlocal freed
        try:
            st = os.lstat(f.path)
        except FileNotFoundError:  # a training renamed its temporary file meanwhile
            return
        if stat.S_ISLNK(st.st_mode) or not _inside(f.path.parent, root):
            raise NotACache(f"{f.path} is not a file inside {root}")  # scan never gives one
        f.path.unlink(missing_ok=True)
        freed += f.size

    for f in plan.stale:
        unlink(f)
    for e in plan.entries:
        for f in e.files:
            unlink(f)
        try:
            e.path.rmdir()
        except OSError as err:
            warn(f"kept {e.path}: {err.strerror} (written to since the scan?)")
    for h in _children(root):
        if h.is_dir(follow_symlinks=False):
            with contextlib.suppress(OSError):  # not empty: an entry of the dataset is kept
                os.rmdir(h.path)
    return freed


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def describe(root: Path, entries: Iterable[Entry]) -> dict[str, Any]:
    """What ``list`` prints, as JSON-ready data."""
    rows: list[dict[str, Any]] = [
        {"dataset": e.dataset, "key": e.key, "path": str(e.path), "bytes": e.size,
         "mb": round(e.size / MB, 1), "videos": e.videos, "last_used": _iso(e.last_used)}
        for e in sorted(entries, key=lambda e: e.last_used, reverse=True)]
    total = sum(r["bytes"] for r in rows)
    return {"root": str(root), "entries": rows,
            "total": {"entries": len(rows), "videos": sum(r["videos"] for r in rows),
                      "bytes": total, "mb": round(total / MB, 1)}}


def _print(d: dict[str, Any]) -> None:
    if not d["entries"]:
        print(f"the cache at {d['root']} is empty")
        return
    print(f"cache {d['root']}")
    width = max(len(r["key"]) for r in d["entries"])
    print(f"  {'dataset':12s}  {'prep key':{width}s}  {'size MB':>9s}  {'videos':>6s}  last used")
    for r in d["entries"]:
        print(f"  {r['dataset'][:12]:12s}  {r['key']:{width}s}  {r['mb']:9.1f}  {r['videos']:6d}"
              f"  {r['last_used']}")
    t = d["total"]
    print(f"  total: {t['entries']} entries, {t['videos']} videos, {t['mb']:.1f} MB")


def _amount(unit: str) -> Callable[[str], float]:
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number of {unit}: {s!r}") from None
        if not math.isfinite(v) or v < 0:
            raise argparse.ArgumentTypeError(f"a number of {unit} >= 0, not {s!r}")
        return v
    return parse


def main(argv: list[str] | None = None, prog: str = "covgs cache") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    ls = sub.add_parser("list", help="the entries, their sizes and when they were last used")
    prune = sub.add_parser("prune", help="remove entries (between trainings)")
    for p in (ls, prune):
        p.add_argument("--cache-dir", help="the cache (default: $COVGS_CACHE, else "
                                           "~/.cache/covgs/learn)")
    ls.add_argument("--json", action="store_true", help="print JSON")
    which = prune.add_mutually_exclusive_group(required=True)
    which.add_argument("--older-than", type=_amount("days"), metavar="DAYS",
                       help="the entries not used for DAYS days")
    which.add_argument("--max-gb", type=_amount("GB"), metavar="GB",
                       help="the least recently used entries, until the cache holds <= GB")
    which.add_argument("--all", action="store_true", help="every entry")
    prune.add_argument("--dry-run", action="store_true", help="print what would go; remove nothing")
    a = ap.parse_args(argv)
    # data imports cv2 and numpy; only its idea of the default root is needed here
    from covgs_perception.learn.data import cache_root

    root = cache_root(a.cache_dir)
    try:
        entries = scan(root)
    except NotACache as e:
        print(f"{prog} {a.cmd}: {root} does not look like a covgs preparation cache, so it is "
              f"left alone: {e}", file=sys.stderr)
        return 2
    if not os.path.lexists(root):
        print(f"no cache at {root}" + (": nothing to prune" if a.cmd == "prune" else ""))
        return 0
    if a.cmd == "list":
        d = describe(root, entries)
        if a.json:
            print(json.dumps(d, indent=2))
        else:
            _print(d)
        return 0
    plan = plan_prune(entries, now=time.time(), older_than_days=a.older_than,
                      max_bytes=None if a.max_gb is None else a.max_gb * GB, everything=a.all)
    verb = "would remove" if a.dry_run else "removed"
    for entry in plan.entries:
        print(f"{verb} {entry.dataset[:12]}/{entry.key} ({entry.size / MB:.1f} MB, "
              f"{entry.videos} videos, last used {_iso(entry.last_used)})")
    for f in plan.stale:
        print(f"{verb} stale {f.path.relative_to(root)} ({f.size / MB:.1f} MB)")
    if a.dry_run:
        freed = plan.freed
    else:
        try:
            freed = apply(plan, root, lambda m: print(f"{prog} prune: {m}", file=sys.stderr))
        except NotACache as e:
            print(f"{prog} prune: {e}", file=sys.stderr)
            return 2
    kept = len(entries) - len(plan.entries)
    print(f"{'would free' if a.dry_run else 'freed'} {freed / MB:.1f} MB "
          f"({len(plan.entries)} entries, {len(plan.stale)} stale temporary files); "
          f"{kept} entries kept")
    return 0


if __name__ == "__main__":
    sys.exit(main())
