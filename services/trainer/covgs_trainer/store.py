"""Job records in SQLite, and each job's folder on disk.

Layout of the data directory::

    DATA_DIR/trainer.db                  jobs, state history, metrics
    DATA_DIR/jobs/<id>/spec.json         what the worker runs (rewritten for each attempt)
    DATA_DIR/jobs/<id>/log.txt           the job's log, appended by every attempt
    DATA_DIR/jobs/<id>/checkpoint.pt     written by the training code; resumes come from it
    DATA_DIR/jobs/<id>/artifacts/<task>.pt   the model; the training's other outputs beside it

Only the trainer process writes the database (workers report through their pipe), so one
connection behind a lock is enough; WAL keeps every committed change across a SIGKILL.
"""

from __future__ import annotations

import json
import re
import shutil
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    job_id TEXT PRIMARY KEY,
    submission_id TEXT UNIQUE,
    request_digest TEXT NOT NULL,
    task TEXT NOT NULL,
    datasets TEXT NOT NULL,
    hyperparameters TEXT NOT NULL,
    config TEXT NOT NULL,
    metadata TEXT NOT NULL,
    runner TEXT NOT NULL,
    status TEXT NOT NULL,
    message TEXT NOT NULL DEFAULT '',
    created REAL NOT NULL,
    started REAL,
    ended REAL,
    step INTEGER NOT NULL DEFAULT 0,
    total INTEGER NOT NULL DEFAULT 0,
    progress_time REAL,
    attempt INTEGER NOT NULL DEFAULT 0,
    attempt_started REAL,
    attempt_step INTEGER NOT NULL DEFAULT 0,
    resume INTEGER NOT NULL DEFAULT 0,
    stop_requested INTEGER NOT NULL DEFAULT 0,
    artifact TEXT NOT NULL DEFAULT '',
    final_metrics TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS history (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL,
    time REAL NOT NULL,
    status TEXT NOT NULL,
    message TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS history_job ON history(job_id, seq);
CREATE TABLE IF NOT EXISTS metrics (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL,
    key TEXT NOT NULL,
    value REAL NOT NULL,
    step INTEGER NOT NULL,
    time REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS metrics_job ON metrics(job_id, seq);
"""

#: statuses a job never leaves
TERMINAL = ("SUCCEEDED", "FAILED", "STOPPED")

_JSON_FIELDS = ("datasets", "hyperparameters", "config", "metadata", "final_metrics")


@dataclass
class JobRecord:
    job_id: str
    task: str
    datasets: list[str]
    hyperparameters: dict[str, Any]
    config: dict[str, Any]
    metadata: dict[str, Any]
    runner: str
    request_digest: str
    status: str = "PENDING"
    submission_id: str | None = None
    message: str = ""
    created: float = field(default_factory=time.time)
    started: float | None = None
    ended: float | None = None
    step: int = 0
    total: int = 0
    progress_time: float | None = None
    attempt: int = 0
    attempt_started: float | None = None
    attempt_step: int = 0
    resume: bool = False
    stop_requested: bool = False
    artifact: str = ""
    final_metrics: dict[str, float] = field(default_factory=dict)

    @property
    def finished(self) -> bool:
        return self.status in TERMINAL

    def eta(self, now: float | None = None) -> float | None:
        """Seconds left, from the rate of the current attempt (a resumed attempt skips the
        steps it inherited, so they do not count as instant progress)."""
        if self.status != "RUNNING" or not self.total or self.attempt_started is None:
            return None
        done = self.step - self.attempt_step
        if done <= 0 or self.progress_time is None:
            return None
        rate = done / max(self.progress_time - self.attempt_started, 1e-6)
        left = max(self.total - self.step, 0) / rate
        since = (now or time.time()) - self.progress_time
        return max(left - since, 0.0)


@dataclass
class HistoryEntry:
    time: float
    status: str
    message: str


@dataclass
class MetricRow:
    seq: int
    key: str
    value: float
    step: int
    time: float


_COLUMNS = [f.name for f in fields(JobRecord)]


class Store:
    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)
        self.jobs_dir = self.data_dir / "jobs"
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._db = sqlite3.connect(self.data_dir / "trainer.db", check_same_thread=False,
                                   isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    # ------------------------------------------------------------------ folders

    def job_dir(self, job_id: str) -> Path:
        return self.jobs_dir / job_id

    def log_path(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "log.txt"

    def checkpoint_path(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "checkpoint.pt"

    def artifacts_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "artifacts"

    def model_path(self, job_id: str, task: str) -> Path:
        """Where the training writes the model (its curves and such go beside it)."""
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(task).stem) or "model"  # a task may be a file
        return self.artifacts_dir(job_id) / f"{name}.pt"

    # ------------------------------------------------------------------ records

    @staticmethod
    def _row(row: sqlite3.Row) -> JobRecord:
        d = dict(row)
        for k in _JSON_FIELDS:
            d[k] = json.loads(d[k])
        d["resume"] = bool(d["resume"])
        d["stop_requested"] = bool(d["stop_requested"])
        return JobRecord(**d)

    def create(self, rec: JobRecord, message: str = "submitted") -> JobRecord:
        d = asdict(rec)
        for k in _JSON_FIELDS:
            d[k] = json.dumps(d[k])
        self.job_dir(rec.job_id).mkdir(parents=True, exist_ok=True)
        with self._tx() as db:
            db.execute(f"INSERT INTO jobs ({','.join(_COLUMNS)}) VALUES "
                       f"({','.join('?' * len(_COLUMNS))})", [d[c] for c in _COLUMNS])
            db.execute("INSERT INTO history (job_id, time, status, message) VALUES (?,?,?,?)",
                       (rec.job_id, rec.created, rec.status, message))
        return rec

    def get(self, job_id: str) -> JobRecord | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM jobs WHERE job_id=?", (job_id,)).fetchone()
        return self._row(row) if row else None

    def by_submission(self, submission_id: str) -> JobRecord | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM jobs WHERE submission_id=?",
                                   (submission_id,)).fetchone()
        return self._row(row) if row else None

    def list_jobs(self, status: str | None = None) -> list[JobRecord]:
        with self._lock:
            if status:
                rows = self._db.execute("SELECT * FROM jobs WHERE status=? ORDER BY created, rowid",
                                        (status,)).fetchall()
            else:
                rows = self._db.execute("SELECT * FROM jobs ORDER BY created, rowid").fetchall()
        return [self._row(r) for r in rows]

    def update(self, job_id: str, **values: Any) -> None:
        if not values:
            return
        for k in values:
            if k not in _COLUMNS or k == "job_id":
                raise KeyError(k)
        vals = [json.dumps(v) if k in _JSON_FIELDS else v for k, v in values.items()]
        with self._tx() as db:
            db.execute(f"UPDATE jobs SET {','.join(f'{k}=?' for k in values)} WHERE job_id=?",
                       [*vals, job_id])

    def transition(self, job_id: str, status: str, message: str, **values: Any) -> JobRecord:
        """Change the status, append it to the history and set the start/end times."""
        now = time.time()
        rec = self.get(job_id)
        if rec is None:
            raise KeyError(job_id)
        values = {"status": status, "message": message, **values}
        if status == "RUNNING" and rec.started is None:
            values.setdefault("started", now)
        if status in TERMINAL:
            values.setdefault("ended", now)
        vals = [json.dumps(v) if k in _JSON_FIELDS else v for k, v in values.items()]
        with self._tx() as db:
            db.execute(f"UPDATE jobs SET {','.join(f'{k}=?' for k in values)} WHERE job_id=?",
                       [*vals, job_id])
            db.execute("INSERT INTO history (job_id, time, status, message) VALUES (?,?,?,?)",
                       (job_id, now, status, message))
        out = self.get(job_id)
        assert out is not None
        return out

    def note(self, job_id: str, message: str) -> None:
        """A history entry without a change of status (a resume, a stop request)."""
        rec = self.get(job_id)
        if rec is None:
            return
        with self._tx() as db:
            db.execute("INSERT INTO history (job_id, time, status, message) VALUES (?,?,?,?)",
                       (job_id, time.time(), rec.status, message))

    def history(self, job_id: str) -> list[HistoryEntry]:
        with self._lock:
            rows = self._db.execute("SELECT time, status, message FROM history WHERE job_id=? "
                                    "ORDER BY seq", (job_id,)).fetchall()
        return [HistoryEntry(**dict(r)) for r in rows]

    def add_metric(self, job_id: str, key: str, value: float, step: int, t: float) -> None:
        with self._tx() as db:
            db.execute("INSERT INTO metrics (job_id, key, value, step, time) VALUES (?,?,?,?,?)",
                       (job_id, key, value, step, t))

    def metrics(self, job_id: str, key: str | None = None, offset: int = 0) -> list[MetricRow]:
        """The job's metrics in the order they came, from the ``offset``-th on."""
        q = "SELECT seq, key, value, step, time FROM metrics WHERE job_id=?"
        args: list[Any] = [job_id]
        if key:
            q += " AND key=?"
            args.append(key)
        with self._lock:
            rows = self._db.execute(q + " ORDER BY seq LIMIT -1 OFFSET ?",
                                    [*args, offset]).fetchall()
        return [MetricRow(**dict(r)) for r in rows]

    def delete(self, job_id: str) -> None:
        with self._tx() as db:
            for table in ("jobs", "history", "metrics"):
                db.execute(f"DELETE FROM {table} WHERE job_id=?", (job_id,))
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
