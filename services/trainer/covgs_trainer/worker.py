"""One training job in its own process: ``python -m covgs_trainer.worker JOB_DIR``.

The trainer starts it with three pipes:

- stdin: the trainer writes ``stop`` lines; end of file means the trainer died, and the job
  checkpoints and exits so that the next trainer can resume it.
- stdout: JSON lines of events for the trainer (progress, metric, done, stopped, failed).
  Anything else the training code prints goes to the job's log instead, so it cannot corrupt
  the event stream.
- stderr: the job's log file (tracebacks of a crash end up there).

``JOB_DIR/spec.json`` says what to run; ``JOB_DIR/lock`` is held for the life of the process,
so a resumed attempt never runs beside an orphan that is still saving its checkpoint.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import IO, Any

from covgs_trainer.runners import load_runner

#: how long an orphaned worker may take to checkpoint before it exits anyway
ORPHAN_GRACE = 60.0
#: progress events per second at most (the last one of a burst is always sent)
PROGRESS_RATE = 10.0


class _Events:
    def __init__(self, stream: IO[str]) -> None:
        self._stream = stream
        self._lock = threading.Lock()
        self.broken = threading.Event()

    def emit(self, event: str, **fields: Any) -> None:
        if self.broken.is_set():
            return
        line = json.dumps({"event": event, **fields}, default=str)
        with self._lock:
            try:
                self._stream.write(line + "\n")
                self._stream.flush()
            except (BrokenPipeError, OSError, ValueError):
                self.broken.set()


class _Callbacks:
    """What the training loop calls; each is cheap because it runs inside the loop."""

    def __init__(self, events: _Events, log: IO[str], stop: threading.Event) -> None:
        self._events = events
        self._log = log
        self._stop = stop
        self._last_progress = 0.0
        self._pending: tuple[int, int] | None = None

    def on_progress(self, step: int, total: int) -> None:
        now = time.monotonic()
        if now - self._last_progress >= 1.0 / PROGRESS_RATE or step >= total:
            self._last_progress = now
            self._pending = None
            self._events.emit("progress", step=int(step), total=int(total), time=time.time())
        else:
            self._pending = (int(step), int(total))

    def flush(self) -> None:
        if self._pending is not None:
            step, total = self._pending
            self._pending = None
            self._events.emit("progress", step=step, total=total, time=time.time())

    def on_metric(self, key: str, value: float, step: int) -> None:
        self._events.emit("metric", key=str(key), value=float(value), step=int(step),
                          time=time.time())

    def on_log(self, line: str) -> None:
        self._log.write(str(line).rstrip("\n") + "\n")
        self._log.flush()

    def should_stop(self) -> bool:
        return self._stop.is_set()


def _watch_parent(stdin: IO[str], stop: threading.Event, orphaned: threading.Event) -> None:
    for line in stdin:
        if line.strip() == "stop":
            stop.set()
    orphaned.set()
    stop.set()
    # a training step that never returns must not keep an orphan alive for ever
    time.sleep(ORPHAN_GRACE)
    os._exit(3)


def _artifact_of(result: Any, out: Path) -> str:
    for name in ("model_path", "model", "path", "artifact"):
        value = getattr(result, name, None)
        if isinstance(value, str | os.PathLike):
            return str(Path(value).resolve())
    if isinstance(result, str | os.PathLike):
        return str(Path(result).resolve())
    return str(out)


def _metrics_of(result: Any) -> dict[str, float]:
    metrics = getattr(result, "metrics", None) or getattr(result, "final_metrics", None) or {}
    out: dict[str, float] = {}
    if isinstance(metrics, dict):
        for k, v in metrics.items():
            try:
                out[str(k)] = float(v)
            except (TypeError, ValueError):
                continue
    return out


def run(job_dir: Path) -> int:
    spec = json.loads((job_dir / "spec.json").read_text())
    # events get the real stdout; fd 1 becomes the log so stray prints land there
    events = _Events(os.fdopen(os.dup(1), "w", buffering=1))
    os.dup2(2, 1)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    log = sys.stderr

    lock = open(job_dir / "lock", "w")  # noqa: SIM115 - held until the process exits
    fcntl.flock(lock, fcntl.LOCK_EX)

    stop = threading.Event()
    orphaned = threading.Event()
    threading.Thread(target=_watch_parent, args=(sys.stdin, stop, orphaned), daemon=True,
                     name="watch-parent").start()

    log.write(f"--- attempt {spec.get('attempt', 1)} of job {spec['job_id']} "
              f"({'resuming from checkpoint' if spec.get('resume') else 'fresh'}) "
              f"pid {os.getpid()} runner {spec['runner']}\n")
    log.flush()
    callbacks = _Callbacks(events, log, stop)
    runner = None
    try:
        runner = load_runner(spec["runner"])
        config = runner.config(spec["config"], spec["task"])
        out = Path(spec["out"])
        out.parent.mkdir(parents=True, exist_ok=True)
        result = runner.train(
            config, [Path(d) for d in spec["datasets"]], out,
            callbacks=runner.callbacks(callbacks),
            checkpoint=Path(spec["checkpoint"]), resume=bool(spec.get("resume")),
        )
    except BaseException as e:  # every way out is reported to the trainer
        callbacks.flush()
        if runner is not None and isinstance(e, runner.stopped_exception):
            if orphaned.is_set():
                log.write("trainer went away; checkpoint saved for the next trainer to resume\n")
                return 0
            events.emit("stopped", message="stopped on request; checkpoint saved")
            return 0
        traceback.print_exc(file=log)
        log.flush()
        if isinstance(e, KeyboardInterrupt | SystemExit):
            events.emit("failed", message=f"interrupted ({type(e).__name__})")
            return 1
        events.emit("failed", message=f"{type(e).__name__}: {e}")
        return 1
    callbacks.flush()
    events.emit("done", artifact=_artifact_of(result, out), metrics=_metrics_of(result))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m covgs_trainer.worker JOB_DIR", file=sys.stderr)
        return 2
    return run(Path(args[0]))


if __name__ == "__main__":
    sys.exit(main())
