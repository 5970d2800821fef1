"""The trainer's engine: validation of submissions, the queue, worker processes, recovery.

Every change of a job's status goes through :meth:`TrainerService._transition` under one lock,
which writes the record and its history, then announces it on the bus.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from covgs_shared import dataset
from covgs_shared.task import TaskError, load_task

from covgs_trainer.announce import Announcer, NullAnnouncer
from covgs_trainer.config import TrainerConfig
from covgs_trainer.runners import (
    HyperparameterError,
    load_runner,
    runner_spec,
)
from covgs_trainer.store import JobRecord, Store
from covgs_trainer.worker import ORPHAN_GRACE

log = logging.getLogger("covgs.trainer")

RESTARTED = "trainer restarted while the job was running"


class FieldError(ValueError):
    """A request the trainer refuses; ``errors`` are (field, message, type) triples."""

    def __init__(self, errors: list[tuple[str, str, str]], status_code: int = 422) -> None:
        super().__init__("; ".join(f"{f}: {m}" for f, m, _ in errors))
        self.errors = errors
        self.status_code = status_code


class Conflict(RuntimeError):
    pass


@dataclass
class Submission:
    task: str
    datasets: list[str]
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    submission_id: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def digest(self) -> str:
        body = json.dumps([self.task, self.datasets, self.hyperparameters, self.metadata],
                          sort_keys=True, default=str)
        return hashlib.sha256(body.encode()).hexdigest()


def check_dataset(path: Path) -> str | None:
    """Why ``path`` is not a demonstration dataset, or None when it is one."""
    if not path.exists():
        return f"no such directory: {path}"
    if not path.is_dir():
        return f"not a directory: {path}"
    if dataset.is_dataset(path):
        return None
    try:  # opening it says what is missing
        dataset.Dataset(path)
    except dataset.DatasetError as e:
        return f"not a demonstration dataset: {e}"
    except Exception as e:  # a half-written parquet file and the like
        return f"not a demonstration dataset: {type(e).__name__}: {e}"
    return f"not a demonstration dataset: {path}"


@dataclass
class _Attempt:
    job_id: str
    proc: subprocess.Popen[str]
    log: IO[bytes]
    final: dict[str, Any] | None = None
    stop_timer: threading.Timer | None = None
    killed_for_stop: bool = False


class TrainerService:
    def __init__(self, config: TrainerConfig, announcer: Announcer | None = None) -> None:
        self.config = config
        self.store = Store(config.data_dir)
        self.announcer: Announcer = announcer or NullAnnouncer()
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._running: dict[str, _Attempt] = {}
        self._closing = False
        self.recovered = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ life

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="trainer-scheduler", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Let running jobs checkpoint (they resume at the next start), then stop."""
        with self._lock:
            self._closing = True
            self._wake.notify_all()
            attempts = list(self._running.values())
        for a in attempts:
            try:  # end of file on its stdin: the worker checkpoints and exits
                if a.proc.stdin:
                    a.proc.stdin.close()
            except OSError:
                pass
        deadline = time.monotonic() + self.config.stop_grace
        for a in attempts:
            try:
                a.proc.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                log.warning("job %s did not checkpoint in time; killing it", a.job_id)
                a.proc.kill()
        # the supervising threads record the outcomes; give them the chance
        with self._wake:
            self._wake.wait_for(lambda: not self._running, timeout=5.0)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.announcer.close()
        self.store.close()

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for rec in self.store.list_jobs():
            out[rec.status] = out.get(rec.status, 0) + 1
        return out

    # ------------------------------------------------------------------ requests

    def submit(self, sub: Submission) -> tuple[JobRecord, bool]:
        """(the job, True when it was created now); a repeated submission_id returns the
        job it made before when the request is the same, and is refused otherwise."""
        digest = sub.digest()
        with self._lock:
            if sub.submission_id:
                old = self.store.by_submission(sub.submission_id)
                if old is not None:
                    if old.request_digest != digest:
                        raise FieldError([(
                            "submission_id",
                            f"already used by job {old.job_id} for a different request",
                            "conflict",
                        )], status_code=409)
                    return old, False
        errors: list[tuple[str, str, str]] = []
        try:
            load_task(sub.task)
        except TaskError as e:
            errors.append(("task", str(e), "unknown_task"))
        if not sub.datasets:
            errors.append(("datasets", "at least one dataset is needed", "missing"))
        datasets = []
        for i, d in enumerate(sub.datasets):
            path = Path(d).expanduser().resolve()
            datasets.append(str(path))
            why = check_dataset(path)
            if why:
                errors.append((f"datasets[{i}]", why,
                               "missing" if "no such" in why else "not_a_dataset"))
        spec = runner_spec(sub.task, self.config.runner)
        try:
            runner = load_runner(spec)
            config = runner.config_dict(sub.hyperparameters, sub.task)
        except HyperparameterError as e:
            for name in e.fields or [""]:
                errors.append((f"hyperparameters.{name}" if name else "hyperparameters",
                               str(e), "value_error"))
            config = {}
        if errors:
            raise FieldError(errors)
        rec = JobRecord(
            job_id=f"job-{uuid.uuid4().hex[:12]}", task=sub.task, datasets=datasets,
            hyperparameters=dict(sub.hyperparameters), config=config,
            metadata=dict(sub.metadata), runner=spec, request_digest=digest,
            submission_id=sub.submission_id,
        )
        with self._lock:
            if sub.submission_id:  # a concurrent twin may have won while we validated
                old = self.store.by_submission(sub.submission_id)
                if old is not None:
                    return old, False
            self.store.create(rec)
            self.announcer.publish(rec)
            self._wake.notify_all()
        return rec, True

    def stop(self, job_id: str) -> tuple[JobRecord, bool]:
        """(the job, whether a stop was started); a finished job is left as it is."""
        with self._lock:
            rec = self.store.get(job_id)
            if rec is None:
                raise KeyError(job_id)
            if rec.finished:
                return rec, False
            if rec.status == "PENDING":
                return self._transition(job_id, "STOPPED", "stopped before it started"), True
            if not rec.stop_requested:
                self.store.update(job_id, stop_requested=True)
                self.store.note(job_id, "stop requested; waiting for the job to checkpoint")
            a = self._running.get(job_id)
            if a is not None and a.stop_timer is None:
                try:
                    if a.proc.stdin:
                        a.proc.stdin.write("stop\n")
                        a.proc.stdin.flush()
                except OSError:
                    pass
                a.stop_timer = threading.Timer(self.config.stop_grace, self._kill_unstopped,
                                               args=(a,))
                a.stop_timer.daemon = True
                a.stop_timer.start()
            out = self.store.get(job_id)
            assert out is not None
            return out, True

    def delete(self, job_id: str) -> None:
        with self._lock:
            rec = self.store.get(job_id)
            if rec is None:
                raise KeyError(job_id)
            if not rec.finished:
                raise Conflict(f"job {job_id} is {rec.status}; stop it first")
            self.store.delete(job_id)

    # ------------------------------------------------------------------ engine

    def _transition(self, job_id: str, status: str, message: str, **values: Any) -> JobRecord:
        with self._lock:
            rec = self.store.transition(job_id, status, message, **values)
            log.info("job %s %s: %s", job_id, status, message)
            self.announcer.publish(rec)
            return rec

    def _loop(self) -> None:
        try:
            self._recover()
        finally:
            self.recovered.set()
        with self._wake:
            while not self._closing:
                self._fill()
                self._wake.wait(1.0)

    def _recover(self) -> None:
        """Decide about every job the last trainer left RUNNING."""
        for rec in self.store.list_jobs("RUNNING"):
            self._wait_for_orphan(rec.job_id)
            with self._lock:
                cur = self.store.get(rec.job_id)  # a stop may have come in while we waited
                if cur is None or cur.status != "RUNNING":
                    continue
                if cur.stop_requested:
                    self._transition(rec.job_id, "STOPPED", f"{RESTARTED}; it had been asked to stop")
                elif self.store.checkpoint_path(rec.job_id).exists():
                    self._transition(rec.job_id, "PENDING",
                                     f"{RESTARTED}; requeued to resume from its checkpoint",
                                     resume=True)
                else:
                    self._transition(rec.job_id, "FAILED",
                                     f"{RESTARTED}; it had no checkpoint to resume from")

    def _wait_for_orphan(self, job_id: str) -> None:
        """A worker of the previous trainer may still be saving its checkpoint: wait for
        it to let go of the job's lock."""
        lock_path = self.store.job_dir(job_id) / "lock"
        if not lock_path.exists():
            return
        deadline = time.monotonic() + ORPHAN_GRACE + 5
        with open(lock_path, "a") as f:
            while True:
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    fcntl.flock(f, fcntl.LOCK_UN)
                    return
                except BlockingIOError:
                    if time.monotonic() > deadline or self._closing:
                        return
                    time.sleep(0.1)

    def _fill(self) -> None:
        if self._closing:
            return
        free = self.config.workers - len(self._running)
        if free <= 0:
            return
        queue = sorted(self.store.list_jobs("PENDING"), key=lambda r: (not r.resume, r.created))
        for rec in queue[:free]:
            try:
                self._launch(rec)
            except Exception as e:  # a job that cannot start must not stall the queue
                log.exception("cannot start job %s", rec.job_id)
                self._transition(rec.job_id, "FAILED", f"could not start a worker: {e}")

    def _launch(self, rec: JobRecord) -> None:
        job_dir = self.store.job_dir(rec.job_id)
        job_dir.mkdir(parents=True, exist_ok=True)
        checkpoint = self.store.checkpoint_path(rec.job_id)
        resume = rec.resume and checkpoint.exists()
        attempt = rec.attempt + 1
        spec = {
            "job_id": rec.job_id, "runner": rec.runner, "task": rec.task,
            "config": rec.config, "datasets": rec.datasets,
            "out": str(self.store.model_path(rec.job_id, rec.task)),
            "checkpoint": str(checkpoint), "resume": resume, "attempt": attempt,
        }
        tmp = job_dir / "spec.json.tmp"
        tmp.write_text(json.dumps(spec, indent=1))
        tmp.replace(job_dir / "spec.json")
        logf = open(self.store.log_path(rec.job_id), "ab")  # noqa: SIM115 - closed by _supervise
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "covgs_trainer.worker", str(job_dir)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=logf, text=True,
                bufsize=1, start_new_session=True, cwd=job_dir,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        except BaseException:
            logf.close()
            raise
        a = _Attempt(job_id=rec.job_id, proc=proc, log=logf)
        self._running[rec.job_id] = a
        how = "resuming from its checkpoint" if resume else "started"
        self._transition(
            rec.job_id, "RUNNING", f"attempt {attempt} {how} (worker pid {proc.pid})",
            attempt=attempt, attempt_started=time.time(), attempt_step=rec.step if resume else 0,
            step=rec.step if resume else 0, resume=False,
        )
        threading.Thread(target=self._supervise, args=(a,), daemon=True,
                         name=f"job-{rec.job_id}").start()

    def _kill_unstopped(self, a: _Attempt) -> None:
        if a.proc.poll() is None:
            a.killed_for_stop = True
            a.proc.kill()

    def _supervise(self, a: _Attempt) -> None:
        assert a.proc.stdout is not None
        for line in a.proc.stdout:
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                continue
            try:
                self._on_event(a, ev)
            except Exception:
                log.exception("bad event from job %s: %r", a.job_id, line[:200])
        rc = a.proc.wait()
        a.log.close()
        if a.stop_timer is not None:
            a.stop_timer.cancel()
        with self._wake:
            try:
                self._finish(a, rc)
            except Exception:
                log.exception("cannot record the end of job %s", a.job_id)
            finally:
                self._running.pop(a.job_id, None)
                self._wake.notify_all()

    def _on_event(self, a: _Attempt, ev: dict[str, Any]) -> None:
        kind = ev.get("event")
        if kind == "progress":
            with self._lock:
                self.store.update(a.job_id, step=int(ev["step"]), total=int(ev["total"]),
                                  progress_time=float(ev.get("time", time.time())))
                rec = self.store.get(a.job_id)
            if rec is not None:
                self.announcer.publish(rec, progress_only=True)
        elif kind == "metric":
            self.store.add_metric(a.job_id, str(ev["key"]), float(ev["value"]), int(ev["step"]),
                                  float(ev.get("time", time.time())))
        elif kind in ("done", "stopped", "failed"):
            a.final = ev

    def _finish(self, a: _Attempt, rc: int) -> None:
        rec = self.store.get(a.job_id)
        if rec is None:
            return
        ev = a.final or {}
        kind = ev.get("event")
        if kind == "done":
            artifact = self._keep_artifact(a.job_id, Path(str(ev.get("artifact", ""))))
            metrics = {str(k): float(v) for k, v in dict(ev.get("metrics") or {}).items()}
            self._transition(a.job_id, "SUCCEEDED", f"model at {artifact}",
                             artifact=artifact, final_metrics=metrics)
        elif kind == "stopped":
            self._transition(a.job_id, "STOPPED", str(ev.get("message", "stopped on request")))
        elif kind == "failed":
            self._transition(a.job_id, "FAILED", str(ev.get("message", "training failed")))
        elif a.killed_for_stop:
            self._transition(a.job_id, "STOPPED",
                             f"killed: it did not stop within {self.config.stop_grace:g} s")
        elif self._closing:
            if rec.stop_requested:
                self._transition(a.job_id, "STOPPED", "trainer shut down after a stop request")
            elif self.store.checkpoint_path(a.job_id).exists():
                self._transition(a.job_id, "PENDING",
                                 "trainer shut down; resumes from its checkpoint at the next start",
                                 resume=True)
            else:
                self._transition(a.job_id, "FAILED",
                                 "trainer shut down while the job was running (no checkpoint)")
        else:
            self._transition(a.job_id, "FAILED", f"worker process died ({_exit_reason(rc)}); "
                             "see the job's log")

    def _keep_artifact(self, job_id: str, path: Path) -> str:
        """The model's path, copied into the job's artifacts when the runner wrote it
        elsewhere (only the job's folder is served)."""
        artifacts = self.store.artifacts_dir(job_id)
        artifacts.mkdir(parents=True, exist_ok=True)
        if not path.is_file():
            return str(path) if str(path) else ""
        try:
            path.resolve().relative_to(artifacts.resolve())
            return str(path.resolve())
        except ValueError:
            dest = artifacts / path.name
            shutil.copy2(path, dest)
            return str(dest.resolve())


def _exit_reason(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"
