"""The trainer on the bus: liveliness, JobStatus on every change, queryables for the list.

Keys (``covgs`` is the deployment root)::

    covgs/alive/trainer/<instance>      liveliness token while the trainer serves
    covgs/trainer/jobs/<id>/status      JobStatus on every status change (and progress, <= 1/s)
    covgs/trainer/jobs                  queryable: one reply, a msgpack array of JobStatus maps
    covgs/trainer/jobs/*/status         queryable: one JobStatus reply per matching job

The list reply is an array (not one message) because replies on one key are consolidated by
the querier: several replies on ``covgs/trainer/jobs`` would arrive as the last one only.
Each element is the same map a JobStatus message has on the wire; :func:`decode_job_list`
reads it back.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import msgpack
import zenoh
from covgs_shared.bus import Node, SessionArgs, TypedPublisher
from covgs_shared.messages import JobStatus
from covgs_shared.wire import decode_as, encode

from covgs_trainer.store import JobRecord

log = logging.getLogger("covgs.trainer.bus")

PROGRESS_PERIOD = 1.0


def job_status(rec: JobRecord) -> JobStatus:
    return JobStatus(job_id=rec.job_id, status=rec.status, message=rec.message, task=rec.task,
                     step=rec.step, total=rec.total, artifact=rec.artifact)


def encode_job_list(records: list[JobRecord]) -> bytes:
    now = time.time()
    maps = []
    for r in records:
        js = job_status(r)
        js.stamp = now
        maps.append(msgpack.unpackb(encode(js), raw=False))
    out = msgpack.packb(maps, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


def decode_job_list(payload: bytes) -> list[JobStatus]:
    """The reply of ``covgs/trainer/jobs`` as JobStatus messages."""
    items = msgpack.unpackb(payload, raw=False)
    if not isinstance(items, list):
        raise ValueError("job list reply is not an array")
    return [decode_as(JobStatus, msgpack.packb(i, use_bin_type=True)) for i in items]


class Announcer(Protocol):
    def publish(self, rec: JobRecord, progress_only: bool = False) -> None: ...

    def ready(self, detail: str) -> None: ...

    def close(self) -> None: ...


class NullAnnouncer:
    """``--no-bus``: the trainer serves HTTP only."""

    def publish(self, rec: JobRecord, progress_only: bool = False) -> None:
        pass

    def ready(self, detail: str) -> None:
        pass

    def close(self) -> None:
        pass


class BusAnnouncer:
    def __init__(self, args: SessionArgs, instance: str | None,
                 list_jobs: Callable[[], list[JobRecord]]) -> None:
        self.node = Node("trainer", args, instance=instance)
        self.keys = self.node.keys
        self._list_jobs = list_jobs
        self._lock = threading.Lock()
        self._pubs: dict[str, TypedPublisher[JobStatus]] = {}
        self._last_progress: dict[str, float] = {}
        self.node.queryable(self.keys.jobs, self._on_list)
        self.node.queryable(self.keys.job_statuses(), self._on_statuses)

    def ready(self, detail: str) -> None:
        self.node.ready(detail)

    def publish(self, rec: JobRecord, progress_only: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            if progress_only and now - self._last_progress.get(rec.job_id, 0.0) < PROGRESS_PERIOD:
                return
            self._last_progress[rec.job_id] = now
            pub = self._pubs.get(rec.job_id)
            if pub is None:
                pub = self.node.publisher(self.keys.job_status(rec.job_id), JobStatus)
                self._pubs[rec.job_id] = pub
        try:
            pub.put(job_status(rec))
            self.node.counters.inc(f"jobs.{rec.status}" if not progress_only else "jobs.progress")
        except zenoh.ZError:
            log.exception("cannot publish the status of %s", rec.job_id)
        if rec.finished:
            with self._lock:
                self._last_progress.pop(rec.job_id, None)
                done = self._pubs.pop(rec.job_id, None)
            if done is not None:
                done.undeclare()

    def _on_list(self, query: Any) -> None:
        query.reply(self.keys.jobs, encode_job_list(self._list_jobs()))

    def _on_statuses(self, query: Any) -> None:
        asked = query.key_expr
        now = time.time()
        for rec in self._list_jobs():
            key = self.keys.job_status(rec.job_id)
            if zenoh.KeyExpr(key).intersects(asked):
                js = job_status(rec)
                js.stamp = now
                query.reply(key, encode(js))

    def close(self) -> None:
        with self._lock:
            pubs = list(self._pubs.values())
            self._pubs.clear()
        for p in pubs:
            with contextlib.suppress(zenoh.ZError):
                p.undeclare()
        self.node.close()
