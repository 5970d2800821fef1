"""The trainer's HTTP API against a real uvicorn server in a subprocess."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import httpx
import pytest
from covgs_trainer.client import ApiError
from trainer_testlib import TrainerProc, wait_job

from tests.conftest import covgs_cmd


def _post(t: TrainerProc, body: dict) -> httpx.Response:
    return httpx.post(f"{t.url}/api/jobs", json=body, timeout=30)


def _fields(r: httpx.Response) -> list[str]:
    return [d["field"] for d in r.json()["detail"]]


def test_full_job_from_submit_to_artifact(shared_trainer: TrainerProc, dataset: Path,
                                          tmp_path: Path) -> None:
    c = shared_trainer.client()
    out = c.submit([str(dataset)], "hammering", {"steps": 20, "lr": 0.5},
                   metadata={"who": "test"})
    job_id = out["job_id"]
    assert out["created"] is True
    job = wait_job(c, job_id)
    assert job["status"] == "SUCCEEDED", job
    assert job["progress"]["step"] == job["progress"]["total"] == 20
    assert job["progress"]["fraction"] == 1.0
    assert job["config"]["steps"] == 20 and job["config"]["lr"] == 0.5
    assert job["metadata"] == {"who": "test"}
    assert job["created"] <= job["started"] <= job["ended"]
    assert [h["status"] for h in job["history"]] == ["PENDING", "RUNNING", "SUCCEEDED"]
    assert job["final_metrics"]["loss"] == pytest.approx(0.5 ** 20)

    metrics = c.metrics(job_id, key="loss")
    assert [m["step"] for m in metrics] == list(range(1, 21))
    assert metrics[-1]["value"] == pytest.approx(0.5 ** 20)
    assert all(m["time"] > 0 for m in metrics)
    assert len(c.metrics(job_id, offset=15)) == 5

    logs = c.logs(job_id)
    assert "step 20/20" in logs["text"]
    assert "a stray print" in logs["text"]  # prints go to the log, not the event stream
    assert logs["finished"] and logs["next_offset"] == logs["size"]
    tail = c.logs(job_id, offset=logs["size"] - 10)
    assert tail["text"] == logs["text"][-10:]

    arts = c.artifacts(job_id)
    assert [(a["name"], a["model"]) for a in arts] == [("hammering.pt", True)]
    assert job["artifact"] == "hammering.pt"
    model = c.download(job_id, tmp_path / "model.json")
    assert json.loads(model.read_text())["datasets"] == [str(dataset)]
    one = httpx.get(f"{shared_trainer.url}{arts[0]['url']}")
    assert one.status_code == 200 and one.content == model.read_bytes()

    assert job_id in [j["job_id"] for j in c.jobs()]
    assert job_id in [j["job_id"] for j in c.jobs(status="SUCCEEDED")]
    assert c.delete(job_id)["deleted"]
    with pytest.raises(ApiError) as e:
        c.job(job_id)
    assert e.value.status == 404


def test_every_4xx_names_the_field(shared_trainer: TrainerProc, dataset: Path,
                                   tmp_path: Path) -> None:
    t = shared_trainer
    ok = {"task": "hammering", "datasets": [str(dataset)]}

    r = _post(t, {**ok, "task": "juggling"})
    assert r.status_code == 422 and _fields(r) == ["task"]
    assert "juggling" in r.json()["detail"][0]["msg"]

    r = _post(t, {**ok, "datasets": [str(dataset), str(tmp_path / "nope")]})
    assert r.status_code == 422 and _fields(r) == ["datasets[1]"]
    assert r.json()["detail"][0]["loc"] == ["body", "datasets", 1]

    r = _post(t, {**ok, "datasets": [str(tmp_path / "nope")]})
    assert r.status_code == 422 and _fields(r) == ["datasets[0]"]

    not_ds = tmp_path / "holiday-photos"
    not_ds.mkdir()
    (not_ds / "beach.txt").write_text("sand")
    r = _post(t, {**ok, "datasets": [str(not_ds)]})
    assert r.status_code == 422 and _fields(r) == ["datasets[0]"]
    assert "not a demonstration dataset" in r.json()["detail"][0]["msg"]

    empty = tmp_path / "empty"
    empty.mkdir()
    r = _post(t, {**ok, "datasets": [str(empty)]})
    assert r.status_code == 422 and _fields(r) == ["datasets[0]"]

    r = _post(t, {**ok, "datasets": []})
    assert r.status_code == 422 and _fields(r) == ["datasets"]

    r = _post(t, {**ok, "hyperparameters": {"lr": 5.0}})
    assert r.status_code == 422 and _fields(r) == ["hyperparameters.lr"]
    r = _post(t, {**ok, "hyperparameters": {"steps": 10, "bogus_knob": 1}})
    assert r.status_code == 422 and _fields(r) == ["hyperparameters.bogus_knob"]

    # several problems at once: all of them are named
    r = _post(t, {"task": "juggling", "datasets": [str(tmp_path / "nope")],
                  "hyperparameters": {"lr": -1}})
    assert r.status_code == 422
    assert sorted(_fields(r)) == ["datasets[0]", "hyperparameters.lr", "task"]

    # malformed bodies: pydantic's 422, with the field named the same way
    r = _post(t, {"datasets": [str(dataset)]})
    assert r.status_code == 422 and _fields(r) == ["task"]
    r = _post(t, {**ok, "datasets": "not-a-list"})
    assert r.status_code == 422 and _fields(r) == ["datasets"]
    r = _post(t, {**ok, "hyperparameters": [1, 2]})
    assert r.status_code == 422 and _fields(r) == ["hyperparameters"]
    r = _post(t, {**ok, "colour": "blue"})
    assert r.status_code == 422 and _fields(r) == ["colour"]
    r = _post(t, {**ok, "submission_id": "has spaces/and slashes"})
    assert r.status_code == 422 and _fields(r) == ["submission_id"]
    r = httpx.post(f"{t.url}/api/jobs", content=b"{not json", timeout=10,
                   headers={"content-type": "application/json"})
    assert r.status_code == 422

    r = httpx.get(f"{t.url}/api/jobs", params={"status": "SLEEPING"})
    assert r.status_code == 422 and _fields(r) == ["status"]
    r = httpx.get(f"{t.url}/api/jobs/job-doesnotexist")
    assert r.status_code == 404 and "job-doesnotexist" in r.json()["detail"]
    for method, path in [("GET", "/logs"), ("GET", "/metrics"), ("GET", "/artifacts"),
                         ("GET", "/model"), ("POST", "/stop"), ("DELETE", "")]:
        r = httpx.request(method, f"{t.url}/api/jobs/job-doesnotexist{path}")
        assert r.status_code == 404, (method, path, r.text)
    r = httpx.get(f"{t.url}/api/jobs/x/logs", params={"offset": -1})
    assert r.status_code == 422 and _fields(r) == ["offset"]

    # nothing of the above made a job
    assert all(j["task"] == "hammering" for j in t.client().jobs())


def test_idempotent_resubmission(shared_trainer: TrainerProc, dataset: Path) -> None:
    t = shared_trainer
    body = {"task": "hammering", "datasets": [str(dataset)], "submission_id": "retry-42",
            "hyperparameters": {"steps": 5}}
    first = _post(t, body)
    assert first.status_code == 201
    again = _post(t, body)
    assert again.status_code == 200
    assert again.json()["job_id"] == first.json()["job_id"]
    assert again.json()["created"] is False
    ids = [j["job_id"] for j in t.client().jobs() if j["submission_id"] == "retry-42"]
    assert ids == [first.json()["job_id"]]

    # the same id for a different request is a conflict, not a silent replay
    other = _post(t, {**body, "hyperparameters": {"steps": 6}})
    assert other.status_code == 409 and _fields(other) == ["submission_id"]
    assert first.json()["job_id"] in other.json()["detail"][0]["msg"]

    job = wait_job(t.client(), first.json()["job_id"])
    assert job["status"] == "SUCCEEDED"
    assert _post(t, body).json()["job_id"] == job["job_id"]  # still, after it finished


def test_stop_and_delete_rules(shared_trainer: TrainerProc, dataset: Path) -> None:
    c = shared_trainer.client()
    job_id = c.submit([str(dataset)], "hammering", {"steps": 2000, "step_time": 0.01})["job_id"]
    wait_job(c, job_id, lambda j: j["status"] == "RUNNING" and j["progress"]["step"] > 3,
             what="the job to make progress")
    running = c.job(job_id)
    assert running["progress"]["total"] == 2000
    assert running["progress"]["eta_seconds"] is not None and running["progress"]["eta_seconds"] > 0

    with pytest.raises(ApiError) as e:
        c.delete(job_id)
    assert e.value.status == 409

    assert c.stop(job_id)["stopped"] is True
    job = wait_job(c, job_id)
    assert job["status"] == "STOPPED", job
    assert "checkpoint" in job["message"]
    assert job["stop_requested"] is True
    assert 0 < job["progress"]["step"] < 2000
    assert (shared_trainer.data_dir / "jobs" / job_id / "checkpoint.pt").exists()
    # stopping a finished job changes nothing; deleting it now works
    again = c.stop(job_id)
    assert again["stopped"] is False and again["status"] == "STOPPED"
    assert c.delete(job_id)["deleted"]


def test_failing_job_is_failed_with_the_error(shared_trainer: TrainerProc, dataset: Path) -> None:
    c = shared_trainer.client()
    job_id = c.submit([str(dataset)], "hammering", {"steps": 10, "fail_at": 3})["job_id"]
    job = wait_job(c, job_id)
    assert job["status"] == "FAILED"
    assert "RuntimeError: deliberate failure at step 3" in job["message"]
    assert "Traceback" in c.logs(job_id)["text"]


def test_cli_submit_wait_list_logs_artifact(shared_trainer: TrainerProc, dataset: Path,
                                            tmp_path: Path) -> None:
    url = ["--url", shared_trainer.url]

    def jobs(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(covgs_cmd("jobs", *url, *args), capture_output=True, text=True,
                              timeout=60)

    r = jobs("submit", "--dataset", str(dataset), "--task", "hammering", "--set", "steps=8",
             "--set", "lr=0.25", "--submission-id", "cli-1", "--wait")
    assert r.returncode == 0, r.stderr
    job_id = r.stdout.splitlines()[0].strip()
    assert f"{job_id} SUCCEEDED" in r.stdout
    assert "8/8" in r.stderr  # the progress bar

    r = jobs("list")
    assert r.returncode == 0 and job_id in r.stdout and "SUCCEEDED" in r.stdout
    r = jobs("get", job_id)
    assert json.loads(r.stdout)["config"]["lr"] == 0.25
    r = jobs("logs", job_id)
    assert "step 8/8" in r.stdout
    r = jobs("logs", job_id, "--follow")
    assert r.returncode == 0 and "step 8/8" in r.stdout
    r = jobs("artifact", job_id, "--out", str(tmp_path / "m.json"))
    assert r.returncode == 0 and (tmp_path / "m.json").exists()

    r = jobs("submit", "--dataset", str(dataset), "--set", "steps=5", "--set", "fail_at=2",
             "--wait")
    assert r.returncode == 1 and "FAILED" in r.stdout

    r = jobs("submit", "--dataset", str(tmp_path / "missing"))
    assert r.returncode == 1 and "datasets[0]" in r.stderr

    r = jobs("stop", job_id)
    assert r.returncode == 0 and "already finished" in r.stdout


def test_openapi_schema_lists_the_api(shared_trainer: TrainerProc) -> None:
    schema = httpx.get(f"{shared_trainer.url}/openapi.json").json()
    for path in ("/api/jobs", "/api/jobs/{job_id}", "/api/jobs/{job_id}/logs",
                 "/api/jobs/{job_id}/metrics", "/api/jobs/{job_id}/artifacts",
                 "/api/jobs/{job_id}/model", "/api/jobs/{job_id}/stop", "/healthz"):
        assert path in schema["paths"], path
    submit = schema["components"]["schemas"]["SubmitRequest"]["properties"]
    assert {"task", "datasets", "hyperparameters", "submission_id", "metadata"} <= set(submit)
