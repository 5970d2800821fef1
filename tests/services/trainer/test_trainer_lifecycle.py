"""The trainer across restarts and crashes, its queue, its token and its bus side."""

from __future__ import annotations

import subprocess
import threading
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from covgs_shared.bus import alive, open_session
from covgs_shared.messages import JobStatus
from covgs_shared.wire import decode_as
from covgs_trainer.announce import decode_job_list
from covgs_trainer.config import TrainerConfig
from covgs_trainer.service import RESTARTED, TrainerService
from covgs_trainer.store import JobRecord, Store
from trainer_testlib import TrainerProc, wait_job

from tests.conftest import RouterHandle, covgs_cmd, wait_until

Factory = Callable[..., TrainerProc]


def test_restart_mid_job_resumes_from_checkpoint(trainer_factory: Factory, dataset: Path) -> None:
    t = trainer_factory(workers=1)
    c = t.client()
    done = c.submit([str(dataset)], "hammering", {"steps": 5})["job_id"]
    assert wait_job(c, done)["status"] == "SUCCEEDED"
    long = c.submit([str(dataset)], "hammering",
                    {"steps": 150, "step_time": 0.02, "checkpoint_every": 10})["job_id"]
    wait_job(c, long, lambda j: j["progress"]["step"] >= 25, what="the job past step 25")

    t.kill()  # SIGKILL: no shutdown handler runs
    t.start()  # same data dir and port
    c = t.client()

    job = wait_job(c, long, timeout=40)
    assert job["status"] == "SUCCEEDED", job
    assert job["attempt"] == 2
    messages = [h["message"] for h in job["history"]]
    assert any(RESTARTED in m and "resume" in m for m in messages), messages
    assert any(m.startswith("attempt 2 resuming from its checkpoint") for m in messages)
    assert [h["status"] for h in job["history"]][-3:] == ["PENDING", "RUNNING", "SUCCEEDED"]
    # deterministic resume: the same result as an uninterrupted run
    assert job["final_metrics"]["loss"] == pytest.approx(0.9 ** 150)
    log = c.logs(long)["text"]
    assert "--- attempt 2" in log and "resumed at step" in log

    first = c.job(done)  # the finished job survived the crash untouched
    assert first["status"] == "SUCCEEDED" and len(first["history"]) == 3
    assert c.download(done, t.data_dir.parent / "m.pt").exists()


def test_running_job_without_checkpoint_fails_with_reason(tmp_path: Path) -> None:
    """What a trainer finds at start-up: a job RUNNING that has nothing to resume from."""
    data = tmp_path / "data"
    store = Store(data)
    for job_id in ("job-nockpt", "job-ckpt", "job-stopping"):
        store.create(JobRecord(job_id=job_id, task="hammering", datasets=[], hyperparameters={},
                               config={}, metadata={}, runner="x:y", request_digest=job_id))
        store.transition(job_id, "RUNNING", "attempt 1 started", attempt=1)
    store.checkpoint_path("job-ckpt").write_text("{}")
    store.update("job-stopping", stop_requested=True)
    store.close()

    cfg = TrainerConfig(data_dir=data, bus=None, runner="trainer_fake_runner:train")
    svc = TrainerService(cfg)
    svc._fill = lambda: None  # type: ignore[method-assign]  # decide, do not run
    svc.start()
    assert svc.recovered.wait(10)
    try:
        failed = svc.store.get("job-nockpt")
        assert failed is not None and failed.status == "FAILED"
        assert failed.message.startswith(RESTARTED)
        assert failed.ended is not None
        requeued = svc.store.get("job-ckpt")
        assert requeued is not None and requeued.status == "PENDING" and requeued.resume
        stopped = svc.store.get("job-stopping")
        assert stopped is not None and stopped.status == "STOPPED"
        assert [h.status for h in svc.store.history("job-nockpt")] == ["PENDING", "RUNNING",
                                                                         "FAILED"]
    finally:
        svc.close()


def test_queue_and_a_worker_killed_by_sigkill(trainer_factory: Factory, dataset: Path) -> None:
    t = trainer_factory(workers=1)
    c = t.client()
    crash = c.submit([str(dataset)], "hammering", {"steps": 50, "step_time": 0.02,
                                                   "crash_at": 25})["job_id"]
    after = c.submit([str(dataset)], "hammering", {"steps": 3})["job_id"]
    # one worker: the second job waits its turn
    wait_job(c, crash, lambda j: j["status"] == "RUNNING", what="the first job to run")
    assert c.job(after)["status"] == "PENDING"

    job = wait_job(c, crash)
    assert job["status"] == "FAILED"
    assert "worker process died (killed by signal SIGKILL)" in job["message"]
    assert wait_job(c, after)["status"] == "SUCCEEDED"  # the crash cost no other job
    r = httpx.get(f"{t.url}/healthz")
    assert r.json()["jobs"] == {"FAILED": 1, "SUCCEEDED": 1}


def test_token_and_exposed_host(trainer_factory: Factory, tmp_path: Path) -> None:
    t = trainer_factory(token="s3cret")
    assert httpx.get(f"{t.url}/healthz").status_code == 200  # probes need no token
    r = httpx.get(f"{t.url}/api/jobs")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    bad = httpx.get(f"{t.url}/api/jobs", headers={"Authorization": "Bearer wrong"})
    assert bad.status_code == 401
    assert httpx.post(f"{t.url}/api/jobs", json={}).status_code == 401  # before validation
    ok = httpx.get(f"{t.url}/api/jobs", headers={"Authorization": "Bearer s3cret"})
    assert ok.status_code == 200 and ok.json() == {"jobs": []}
    r = subprocess.run(covgs_cmd("jobs", "--url", t.url, "--token", "s3cret", "list"),
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "no jobs" in r.stdout
    r = subprocess.run(covgs_cmd("jobs", "--url", t.url, "list"), capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 1 and "401" in r.stderr

    r = subprocess.run(covgs_cmd("trainer", "--host", "0.0.0.0", "--no-bus", "--data-dir",
                                 str(tmp_path / "x")), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "token" in r.stderr
    with pytest.raises(ValueError, match="token"):
        TrainerConfig(data_dir=tmp_path, host="192.168.1.5")
    assert TrainerConfig(data_dir=tmp_path, host="0.0.0.0", token="t").token == "t"
    assert TrainerConfig(data_dir=tmp_path, host="::1").host == "::1"


def test_bus_status_changes_and_queryables(trainer_factory: Factory, router: RouterHandle,
                                           dataset: Path) -> None:
    args = router.args()
    session = open_session(args)
    keys = args.keys()
    seen: list[JobStatus] = []
    lock = threading.Lock()

    def on_sample(sample: object) -> None:
        msg = decode_as(JobStatus, sample.payload.to_bytes())  # type: ignore[attr-defined]
        with lock:
            seen.append(msg)

    sub = session.declare_subscriber(keys.job_statuses(), on_sample)
    try:
        t = trainer_factory(bus_argv=args.to_argv())
        wait_until(lambda: alive(session, keys, "trainer"), timeout=10, what="the trainer token")
        c = t.client()
        job_id = c.submit([str(dataset)], "hammering", {"steps": 4})["job_id"]
        assert wait_job(c, job_id)["status"] == "SUCCEEDED"

        def statuses() -> list[str]:
            with lock:
                return [m.status for m in seen if m.job_id == job_id]

        wait_until(lambda: "SUCCEEDED" in statuses(), timeout=10, what="SUCCEEDED on the bus")
        changes = [s for i, s in enumerate(statuses()) if i == 0 or statuses()[i - 1] != s]
        assert changes == ["PENDING", "RUNNING", "SUCCEEDED"]
        with lock:
            last = [m for m in seen if m.job_id == job_id][-1]
        assert last.artifact.endswith("hammering.pt") and last.task == "hammering"
        assert last.step == last.total == 4

        replies = [r.ok for r in session.get(keys.jobs, timeout=5) if r.ok is not None]
        assert len(replies) == 1
        listed = decode_job_list(replies[0].payload.to_bytes())
        assert [(j.job_id, j.status) for j in listed] == [(job_id, "SUCCEEDED")]

        one = [decode_as(JobStatus, r.ok.payload.to_bytes())
               for r in session.get(keys.job_status(job_id), timeout=5) if r.ok is not None]
        assert [j.status for j in one] == ["SUCCEEDED"]
    finally:
        sub.undeclare()
        session.close()


def test_graceful_shutdown_checkpoints_and_requeues(trainer_factory: Factory,
                                                    dataset: Path) -> None:
    t = trainer_factory(workers=1)
    c = t.client()
    job_id = c.submit([str(dataset)], "hammering", {"steps": 100, "step_time": 0.02,
                                                    "checkpoint_every": 1000})["job_id"]
    wait_job(c, job_id, lambda j: j["progress"]["step"] >= 10, what="the job past step 10")
    t.stop()  # SIGTERM: the worker is told to checkpoint before the trainer exits
    # uvicorn re-raises the signal once it has shut down cleanly
    assert t.proc is not None and t.proc.returncode in (0, -15), t.output()
    t.start()
    c = t.client()
    job = wait_job(c, job_id)
    assert job["status"] == "SUCCEEDED"
    messages = [h["message"] for h in job["history"]]
    assert any("trainer shut down; resumes from its checkpoint" in m for m in messages), messages
    assert job["attempt"] == 2
