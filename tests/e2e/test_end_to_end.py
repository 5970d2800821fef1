"""Issue 7: the whole system, end to end, small.

A tiny training run through the trainer's REST API (the real training library, a few
optimisation steps on two short demonstrations), the model fetched over HTTP, then one
lockstep trial through real processes: router, simulator, the perception service serving
that model, and the UVS controller (``covgs eval trials --errors perception``). It checks that
the loop runs: errors flow frame by frame, the controller measures its Jacobian and servos,
and the error it servos falls. It does not check that the hammer hits the nail: a model of a
few steps is not the paper's model (the full evaluation is ``covgs eval trials``, a benchmark).
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import covgs_cmd, free_port, wait_until

pytest.importorskip("covgs_sim.service")
pytest.importorskip("covgs_perception.learn.train")
pytest.importorskip("covgs_trainer")
httpx = pytest.importorskip("httpx")

W, H = 160, 120  # small frames: every process here pays per pixel
#: a small model and a run of some seconds; the keys are TrainConfig's
#: (covgs_perception.learn.train). 400 steps: a model of 24 steps selects features nearly at
#: random from frame to frame (ConAcc 0.5 on robot videos), and no controller can servo that;
#: with 150 the servoed error ended 0.002 under the error at rest, within its jitter (its
#: selections are right in none of the trial's frames, at 400 neither: the error it servos is
#: one the arm moves, not the task's); every second frame of these 30-40 frame demonstrations
#: (the default 4 leaves too few); an ensemble of two members, the default's code path in one
#: round of the trainer's two worker processes (the default four take two)
TINY = {"steps": 400, "n1": 3, "n2": 1, "batch_frames": 2, "sim_batch_frames": 2,
        "max_keypoints": 32, "hidden": 8, "z_dim": 4, "checkpoint_every": 100, "threads": 1,
        "run_keypoints": 48, "run_nodes": 8, "run_line_nodes": 8, "run_lines": 8,
        "train_nodes": 8, "train_lines": 8, "explore_nodes": 4, "explore_lines": 4, "ensemble": 2,
        "frame_stride": 2}


@pytest.fixture
def trainer(tmp_path: Path) -> Iterator[str]:
    """``covgs trainer --no-bus`` with the real training runner, on a free port; its URL."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if k != "COVGS_TRAINER_RUNNER"}
    log = (tmp_path / "trainer.out").open("wb")
    proc = subprocess.Popen(covgs_cmd("trainer", "--no-bus", "--port", str(port), "--data-dir",
                                      str(tmp_path / "trainer"), "--workers", "1"),
                            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    log.close()

    def up() -> bool:
        assert proc.poll() is None, (tmp_path / "trainer.out").read_text()
        try:
            r = httpx.get(f"{url}/healthz", timeout=1.0)
        except httpx.TransportError:
            return False
        return r.status_code == 200 and bool(r.json()["ready"])

    try:
        wait_until(up, timeout=30, poll=0.1, what="the trainer to serve")
        yield url
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_train_over_rest_then_one_lockstep_trial_with_learned_errors(trainer: str, tmp_path: Path) -> None:
    # 1. four short demonstrations of hammer A, small frames
    demos = tmp_path / "demos" / "A"
    rec = subprocess.run(covgs_cmd("demos", "record", "--hammer", "A", "--episodes", "4", "--out", str(demos),
                                   "--width", str(W), "--height", str(H), "--fps", "10",
                                   "--min-frames", "30", "--max-frames", "40", "--workers", "1"),
                         capture_output=True, text=True, timeout=120)
    assert rec.returncode == 0, rec.stdout + rec.stderr

    # 2. a tiny training job through the REST API; the model over HTTP
    r = httpx.post(f"{trainer}/api/jobs", json={"task": "hammering", "datasets": [str(demos)],
                                                "hyperparameters": TINY}, timeout=30)
    assert r.status_code == 201, r.text
    job_id = r.json()["job_id"]

    def finished() -> dict | None:
        job = httpx.get(f"{trainer}/api/jobs/{job_id}", timeout=10).json()
        return job if job["status"] in ("SUCCEEDED", "FAILED", "STOPPED") else None

    job = wait_until(finished, timeout=120, poll=0.2, what="the training job to finish")
    logs = httpx.get(f"{trainer}/api/jobs/{job_id}/logs", timeout=10).json()["text"]
    assert job["status"] == "SUCCEEDED", (job, logs[-2000:])
    m = httpx.get(f"{trainer}/api/jobs/{job_id}/model", timeout=30)
    assert m.status_code == 200 and len(m.content) > 0
    model = tmp_path / "hammering.pt"
    model.write_bytes(m.content)

    # 3. one lockstep trial: router, sim, perception with that model, a UVS controller
    out = tmp_path / "trial.json"
    run = subprocess.run(
        covgs_cmd("eval", "trials", "--errors", "perception", "--model", str(model), "--hammers", "A",
                  "--trials", "1", "--seed", "3", "--max-sim-time", "10", "--max-wall", "90",
                  "--json", str(out), "--log-dir", str(tmp_path / "logs"),
                  f"--sim-arg=--width={W}", f"--sim-arg=--height={H}"),
        capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stdout + run.stderr
    (res,) = json.loads(out.read_text())["results"]
    assert res["method"] == "covgs-il+uvs:hammering"
    (d,) = res["details"]
    norms = [n for n in d["error_norms"] if n is not None]
    phases = [p for p in d["phases"] if p]
    why = f"{d}\n{run.stdout}"
    # the lockstep loop ran on learned errors: one for (nearly) every frame, no stall
    assert d["steps"] >= 50 and len(norms) >= 0.95 * len(d["error_norms"]), why
    assert d["kicks"] <= 1, why
    # the controller measured its Jacobian, then servoed
    assert phases[0] == "EXPLORE" and {"SERVO", "CONVERGED"} & set(phases), why
    # the error it servos falls: the median of the last ten servoing frames below that of the
    # first frames (the arm at rest); not the trial's last frames, which may be a re-probe's
    servo = [n for n, p in zip(d["error_norms"], d["phases"], strict=True) if n is not None and p == "SERVO"]
    assert len(servo) >= 10 and statistics.median(servo[-10:]) < statistics.median(norms[:3]), why

    # 4. the selection evaluation of that model, a row per dataset, on a few of its frames
    sel = tmp_path / "selection.json"
    ev = subprocess.run(covgs_cmd("eval", "selection", "--model", str(model), "--videos", str(demos),
                                  "--max-frames", "6", "--threads", "1", "--by-dataset",
                                  "--json", str(sel)),
                        capture_output=True, text=True, timeout=120)
    assert ev.returncode == 0, ev.stdout + ev.stderr
    records = json.loads(sel.read_text())["results"]
    assert {(r["method"], r["constraint"]) for r in records} == {
        (m, c) for m in ("covgs", "random", "hand_tracking") for c in ("point_to_point", "line_to_line")}
    # a dataset is named as it was given on the command line
    assert all(r["hammer"] == "A" and r["dataset"] == str(demos) and r["datasets"] == [str(demos)]
               and 0.0 <= r["acc"] <= 1.0 and r["frames"] > 0 for r in records), records
    assert f"| A ({demos}) |" in ev.stdout and (tmp_path / "selection.md").exists()
