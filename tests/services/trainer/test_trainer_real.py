"""The trainer with the real training library (``covgs_perception.learn.train``) on a tiny
demonstration dataset: a few optimisation steps of a small model, a few seconds."""

from __future__ import annotations

import importlib.util
import subprocess
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from trainer_testlib import TrainerProc, wait_job

from tests.conftest import covgs_cmd

Factory = Callable[..., TrainerProc]

#: a model and a run small enough for a test; the defaults are the real thing (two members,
#: not the default four: the ensemble's code path in one round of two worker processes)
TINY = {"steps": 16, "n1": 3, "n2": 1, "batch_frames": 2, "sim_batch_frames": 2,
        "max_keypoints": 32, "hidden": 8, "z_dim": 4, "checkpoint_every": 2, "threads": 1,
        "run_keypoints": 48, "run_nodes": 8, "run_lines": 8, "train_nodes": 8, "train_lines": 8,
        "explore_nodes": 4, "explore_lines": 4, "ensemble": 2}


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two demonstrations of hammer A: recorded in the simulator when it is installed, else
    drawn by the perception tests' synthetic scene (same dataset format either way)."""
    out = tmp_path_factory.mktemp("demos") / "A"
    if importlib.util.find_spec("covgs_sim.demos") is not None:
        # small frames and short episodes: the test is about the service, not the model
        r = subprocess.run(covgs_cmd("demos", "record", "--hammer", "A", "--episodes", "2",
                                     "--out", str(out), "--width", "160", "--height", "120",
                                     "--fps", "10", "--min-frames", "20", "--max-frames", "24"),
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        return out
    synth = pytest.importorskip("tests.services.perception.learn.synth")
    from covgs_shared.dataset import DatasetWriter

    src = synth.SynthDataset(hammer="A", episodes=2, length=16, size=(160, 120))
    with DatasetWriter(out, fps=30, cameras=src.cameras, info={"task": "hammering"}) as w:
        for i, ep in enumerate(src.episodes):
            for fr in src.frames(i):
                w.add_frame(fr.images, fr.truth, fr.joints)
            w.end_episode({"hammer": ep.hammer, "kind": ep.kind})
    return out


def test_real_training_job_through_a_trainer_crash(trainer_factory: Factory, demos: Path,
                                                   tmp_path: Path) -> None:
    """Submit, SIGKILL the trainer mid-training, restart it: the job resumes from the
    library's checkpoint and ends with a model that loads."""
    pytest.importorskip("covgs_perception.learn.train")
    t = trainer_factory(runner=None, workers=1)  # the default runner: the real library
    c = t.client()

    def refused(hp: dict) -> list[str]:
        r = httpx.post(f"{t.url}/api/jobs", json={"task": "hammering", "datasets": [str(demos)],
                                                  "hyperparameters": hp}, timeout=60)
        assert r.status_code == 422, r.text
        return [d["field"] for d in r.json()["detail"]]

    # range checks are TrainConfig's own, mapped to the field
    assert refused({"lr": -1.0}) == ["hyperparameters.lr"]
    assert refused({"beta": 1.5}) == ["hyperparameters.beta"]
    assert refused({"lr": "fast"}) == ["hyperparameters.lr"]
    assert refused({"steps": 0}) == ["hyperparameters.steps"]
    assert refused({"not_a_knob": 1}) == ["hyperparameters.not_a_knob"]
    assert refused({"task": "other"}) == ["hyperparameters.task"]

    job_id = c.submit([str(demos)], "hammering", TINY, submission_id="real-1")["job_id"]
    wait_job(c, job_id, lambda j: j["progress"]["step"] >= 3, timeout=40,
             what="the real training past step 3")
    t.kill()
    t.start()
    c = t.client()
    job = wait_job(c, job_id, timeout=50)
    log = c.logs(job_id)["text"]
    assert job["status"] == "SUCCEEDED", (job, log[-2000:])
    assert job["attempt"] == 2
    assert "resumed from" in log  # the library's own message: it loaded the checkpoint
    assert "training frames" in log
    assert job["progress"]["step"] == job["progress"]["total"] == TINY["steps"]
    assert job["config"]["hidden"] == 8 and job["config"]["lr"] == 2e-3  # defaults filled in
    assert "loss/order_total" in job["final_metrics"]
    assert "loss/order_total" in {m["key"] for m in c.metrics(job_id)}

    names = {a["name"]: a for a in c.artifacts(job_id)}
    assert names["hammering.pt"]["model"] is True
    assert "hammering.curves.json" in names
    model_file = c.download(job_id, tmp_path / "hammering.pt")

    from covgs_perception.learn.model import load_model

    assert load_model(model_file) is not None
