"""The perception service between real processes: a router, ``covgs perception`` as a
subprocess, and the test as another Zenoh client publishing camera frame sets (two cameras,
the same ``frame_id``) and reading GeometricError, overlays and the service's Status.

Models are real ``covgs_perception.learn.model`` files, untrained (``perception_runner``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
from covgs_shared.messages import GeometricError, Image
from covgs_shared.task import load_task
from covgs_shared.wire import encode
from perception_testlib import (
    CAMERAS,
    Bus,
    K,
    PerceptionProc,
    TrainerProc,
    make_dataset,
    make_model,
)

from tests.conftest import RouterHandle, wait_until

TASK = load_task("hammering")
Models = dict[str, tuple[Path, str]]
Start = Callable[..., PerceptionProc]


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> Models:
    """name -> (file, model id): two small models, and one of the default (slower) size."""
    d = tmp_path_factory.mktemp("models")
    out = {}
    for name, seed, small in (("one", 1, True), ("two", 2, True), ("slow", 3, False)):
        path = d / f"{name}.pt"
        out[name] = (path, make_model(path, model_id=f"{name}-{seed}", seed=seed, small=small))
    return out


@pytest.fixture
def bus(router: RouterHandle) -> Iterator[Bus]:
    b = Bus(router)
    yield b
    b.close()


@pytest.fixture
def start(router: RouterHandle, bus: Bus, tmp_path: Path) -> Iterator[Start]:
    """start(*args) runs ``covgs perception --cameras a,b ARGS`` and waits until it is ready."""
    procs: list[PerceptionProc] = []

    def _start(*args: str, ready: bool = True) -> PerceptionProc:
        p = PerceptionProc(router, ["--cameras", ",".join(CAMERAS), *args], tmp_path)
        procs.append(p)
        return p.wait_ready(bus) if ready else p

    yield _start
    for p in procs:
        p.stop()


class Pacer(threading.Thread):
    """Publishes frame sets 0, 1, 2... at ``rate`` Hz until stopped."""

    def __init__(self, bus: Bus, rate: float, first: int = 0) -> None:
        super().__init__(daemon=True)
        self.bus, self.period, self.next_id = bus, 1.0 / rate, first
        self.halt = threading.Event()

    def run(self) -> None:
        t = time.monotonic()
        while not self.halt.is_set():
            self.bus.publish_set(self.next_id)
            self.next_id += 1
            t += self.period
            self.halt.wait(max(0.0, t - time.monotonic()))

    def stop(self) -> int:
        """Stop; the last frame id published."""
        self.halt.set()
        self.join(5)
        return self.next_id - 1


def test_errors_for_frame_sets_with_overlays(start: Start, bus: Bus, models: Models) -> None:
    path, mid = models["one"]
    svc = start("--model", str(path), "--overlay")
    blank = {"b": np.full((bus.height, bus.width, 3), 90, np.uint8)}  # no features at all
    for fid in (7, 8, 9):
        stamp = bus.publish_set(fid, pixels=blank if fid == 9 else None)
        msg = bus.wait_error(fid)
        got = time.time()
        assert msg.task == "hammering" and msg.source == "learned" and msg.model == mid
        assert msg.image_seq == fid and msg.image_stamp == pytest.approx(stamp)
        assert 0.0 <= msg.latency <= got - stamp + 0.01
        # one block per camera per constraint, camera-major, constraints in task order
        assert [(b.camera, b.name) for b in msg.blocks] == [
            (cam, c.name) for cam in sorted(CAMERAS) for c in TASK.constraints]
        for b, c in zip(msg.blocks, [c for _ in CAMERAS for c in TASK.constraints], strict=True):
            assert b.kind == c.kind and b.error.shape == (c.dim,)
            assert b.pixels.shape == ({"point_to_point": 2, "line_to_line": 4}[c.kind], 2)
        np.testing.assert_array_equal(msg.error, GeometricError.stack(msg.blocks))
        assert msg.error.shape == (len(CAMERAS) * TASK.dim_per_camera,)
        for b in msg.blocks:
            if b.camera == "b" and fid == 9:  # a featureless image: no instance, NaN
                assert np.isnan(b.error).all() and len(b.scores) == 0
            else:
                assert np.isfinite(b.pixels).all() and len(b.scores) == 1
                assert 0.0 < b.scores[0] <= 1.0
                assert ((b.pixels >= 0) & (b.pixels <= [bus.width, bus.height])).all()
        # the selection drawn on every camera's image, for the same frame
        over = wait_until(lambda f=fid: o if len(o := bus.overlays_of(f)) == 2 else None,
                          what=f"overlays of frame {fid}")
        for cam, img in over.items():
            assert (img.width, img.height, img.encoding) == (bus.width, bus.height, "rgb8")
            featureless = cam == "b" and fid == 9
            sent = blank["b"] if featureless else bus.pixels[cam]
            assert np.array_equal(img.rgb(), sent) == featureless, cam  # drawn where selected
    c = wait_until(lambda: (k := bus.counters(svc.instance)).get("errors_published", 0) >= 3 and k,
                   what="the Status counting three errors")
    assert c["images"] == 6 and c.get("process_errors", 0) == 0 and c["model_swaps"] == 1


@pytest.mark.parametrize("use_mask", [True, False])
def test_no_features_on_the_robots_own_pixels(start: Start, bus: Bus, models: Models,
                                              use_mask: bool) -> None:
    """An image whose self mask covers it all leaves its camera without features (NaN), the
    other camera's image without one is served as before; ``--set self_mask=0`` ignores it."""
    svc = start("--model", str(models["one"][0]), *([] if use_mask else ["--set", "self_mask=0"]))
    everything = {"a": np.ones((bus.height, bus.width), bool)}
    bus.publish_set(5, self_masks=everything)
    msg = bus.wait_error(5)
    for b in msg.blocks:
        masked = b.camera == "a" and use_mask
        assert np.isnan(b.error).all() == masked, (b.camera, b.name)
        assert len(b.scores) == (0 if masked else 1)
    assert bus.counters(svc.instance).get("process_errors", 0) == 0


@pytest.mark.parametrize("stereo", [True, False])
def test_calibrated_views_are_chosen_together_with_stereo_on(start: Start, bus: Bus,
                                                             models: Models, stereo: bool) -> None:
    """The images' K and T_world_cam reach the model: with ``stereo`` on, the two cameras'
    point-to-point picks lie on each other's epipolar lines (a rectified pair: on one row)."""
    from covgs_perception.learn.stereo import CameraModel, epipolar_distance, fundamental

    svc = start("--model", str(models["one"][0]), "--set", f"stereo={4 if stereo else 0}",
                "--set", "stereo_top=64")
    T_b = np.eye(4)
    T_b[0, 3] = 0.2
    poses = {"a": np.eye(4), "b": T_b}
    F = fundamental(CameraModel(K, poses["a"]), CameraModel(K, poses["b"]))
    # camera b sees camera a's image 5 rows down: each feature's twin is off its line
    shifted = {"a": bus.pixels["a"], "b": np.ascontiguousarray(np.roll(bus.pixels["a"], 5, 0))}
    bus.publish_set(3, pixels=shifted, poses=poses)
    pp = {b.camera: b.pixels for b in bus.wait_error(3).blocks if b.kind == "point_to_point"}
    d = float(np.max(epipolar_distance(F, pp["a"], pp["b"])))
    assert (d < 2.5) if stereo else (d > 5.0), d  # (1.8 and 14.6 px when written)
    # a set without the cameras' poses is served with the views apart, and counted
    bus.publish_set(4, pixels=shifted)
    pp = {b.camera: b.pixels for b in bus.wait_error(4).blocks if b.kind == "point_to_point"}
    assert float(np.max(epipolar_distance(F, pp["a"], pp["b"]))) > 5.0
    c = wait_until(lambda: (k := bus.counters(svc.instance)).get("errors_published", 0) >= 2 and k,
                   what="the Status counting two errors")
    assert c.get("frames_without_camera_poses") == 1


def test_a_new_episode_drops_the_image_history(start: Start, bus: Bus, models: Models) -> None:
    """Frames of a new episode (a sim reset) are another scene: the history-keeping model
    (the vote over time) starts afresh, and the error names the episode it describes."""
    svc = start("--model", str(models["one"][0]))
    for fid, episode in ((1, 3), (2, 3), (3, 4), (4, 4)):
        bus.publish_set(fid, episode=episode)
        assert bus.wait_error(fid).episode == episode
    c = wait_until(lambda: (k := bus.counters(svc.instance)).get("errors_published", 0) >= 4 and k,
                   what="the Status counting four errors")
    assert c["episodes"] == 1


def test_hot_swap_without_gap(start: Start, bus: Bus, models: Models) -> None:
    (p1, id1), (p2, id2) = models["one"], models["two"]
    svc = start("--model", str(p1))
    pacer = Pacer(bus, rate=5.0)  # well below what selection sustains: nothing need be dropped
    pacer.start()
    try:
        wait_until(lambda: sum(m.model == id1 for _, m in bus.received()) >= 4, timeout=20,
                   what="errors of the first model")
        swap_at = pacer.next_id
        bus.announce_job("job-swap", str(p2))
        wait_until(lambda: sum(m.model == id2 for _, m in bus.received()) >= 4, timeout=20,
                   what="errors of the second model")
    finally:
        last = pacer.stop()
    bus.wait_error(last)
    errs = [m for _, m in bus.received()]
    seqs = [m.image_seq for m in errs]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    # one switch, old model before, new model after, never back
    ids = [m.model for m in errs]
    n_old = ids.count(id1)
    assert ids == [id1] * n_old + [id2] * (len(ids) - n_old), ids
    switch = errs[n_old].image_seq
    assert switch >= swap_at - 2, (switch, swap_at)  # not before the announcement
    # No gap: every frame set published from the first error to the last got an error, except
    # at most one (a set overwritten in the one-slot mailbox while the worker was busy during
    # the load of the new model).
    missing = sorted(set(range(seqs[0], last + 1)) - set(seqs))
    assert len(missing) <= 1, f"frames without an error: {missing} (switch at {switch})"
    c = wait_until(lambda: (k := bus.counters(svc.instance)).get("model_swaps", 0) >= 2 and k,
                   what="a Status counting the swap")
    assert c["model_swaps"] == 2 and c.get("model_load_errors", 0) == 0
    # a job whose model cannot be loaded is counted, and the current model goes on serving
    bus.announce_job("job-bad", str(p2.with_name("missing.pt")))
    wait_until(lambda: bus.counters(svc.instance).get("model_load_errors", 0) == 1,
               what="the failed load in the Status")
    bus.publish_set(last + 1)
    assert bus.wait_error(last + 1).model == id2
    assert bus.counters(svc.instance)["model_swaps"] == 2


def test_newest_frame_set_when_selection_is_slower(start: Start, bus: Bus, models: Models) -> None:
    path, _ = models["slow"]  # the default model size: ~40 ms a frame set here
    svc = start("--model", str(path))
    bus.publish_set(0)
    bus.wait_error(0)  # warm
    # sets every 5 ms: several times faster than the model selects (at 50 Hz it kept up with
    # half of them once the selection got cheaper, so the flood would not stay one)
    pacer = Pacer(bus, rate=200.0, first=1)
    pacer.start()
    try:
        wait_until(lambda: len(bus.received()) >= 8 and pacer.next_id > 100, timeout=30,
                   what="errors during two seconds of flood")
    finally:
        last = pacer.stop()
    bus.wait_error(last)  # the newest set is always served in the end
    errs = [m for _, m in bus.received()]
    seqs = [m.image_seq for m in errs]
    assert seqs == sorted(seqs) and len(errs) < last  # far fewer errors than sets: skipped
    c = wait_until(lambda: (k := bus.counters(svc.instance)).get("errors_published") == len(errs)
                   and k, what="a Status after the last error")
    # every complete set was either served or skipped for a newer one, and skips are counted
    assert c["dropped"] > 0 and c["images"] == 2 * (last + 1)
    assert c["errors_published"] + c["dropped"] + c.get("incomplete", 0) == last + 1, c
    # Recent frames: when the worker finished one set it took the newest one. So each error is
    # of a set no older than the last set published (by then) 0.25 s before the previous error
    # left the service (its publication time is image_stamp + latency; same clock).
    published = sorted(bus.published.items())
    for prev, cur in zip(errs[1:], errs[2:], strict=False):
        freed = prev.image_stamp + prev.latency - 0.25
        newest = max((f for f, t in published if t <= freed), default=0)
        assert cur.image_seq >= newest, (cur.image_seq, newest, prev.image_seq)
    lat = [m.latency for m in errs[1:]]
    assert max(lat) < 3.0, lat  # no backlog: a queue would have grown for the whole flood


def test_malformed_images_are_counted_and_dropped(start: Start, bus: Bus, models: Models) -> None:
    path, mid = models["one"]
    svc = start("--model", str(path))
    bus.publish_set(1)
    bus.wait_error(1)
    key = bus.keys.image("a")
    good = msgpack.unpackb(encode(Image(camera="a", width=4, height=4, encoding="rgb8",
                                        data=np.zeros((4, 4, 3), np.uint8), K=np.eye(3))))
    wrong_shape = {**good, "height": 5}
    bad = [
        b"\xc1 not msgpack",
        msgpack.packb([1, 2, 3]),  # not a map
        msgpack.packb({"schema": "covgs.Image/1", "camera": "a"}),  # missing fields
        msgpack.packb(wrong_shape),  # data does not have the shape it says
        encode(GeometricError(task="x", error=np.zeros(1), blocks=[], image_seq=0)),  # wrong type
    ]
    for payload in bad:
        bus.put_raw(key, payload)
    bus.publish_set(2)
    assert bus.wait_error(2).model == mid
    c = wait_until(lambda: (k := bus.counters(svc.instance)).get("malformed", 0) >= len(bad) and k,
                   what="the malformed payloads in the Status")
    assert c["malformed"] == len(bad)
    for reason in ("not_msgpack", "not_a_map", "missing_field", "bad_field", "unknown_schema"):
        assert c.get(f"malformed.{reason}") == 1, (reason, c)
    assert c["images"] == 4 and c.get("callback_errors", 0) == 0 and svc.running()


def test_model_from_a_trainer_over_http(start: Start, bus: Bus, tmp_path: Path) -> None:
    """A real ``covgs trainer`` whose runner writes a real model; the service, started with
    ``--trainer-url`` only, waits for the job, downloads its model over HTTP and serves it."""
    from covgs_perception.learn.model import load_model
    from covgs_perception.service import fetch_artifact, newest_job

    trainer = TrainerProc(tmp_path / "trainer")
    try:
        # the service starts at the same time, and asks until the trainer has a model
        svc = start("--trainer-url", trainer.url, "--wait-model", "90", "--no-follow-jobs",
                    ready=False)
        trainer.wait_ready()
        assert newest_job(trainer.url, "hammering") is None
        job_id = trainer.submit(make_dataset(tmp_path), model_id="from-http")
        job = wait_until(lambda: (j := trainer.job(job_id))["status"] in ("SUCCEEDED", "FAILED") and j,
                         timeout=60, what="the job to finish")
        assert job["status"] == "SUCCEEDED", (job, trainer.output())
        # the URL the service uses: the job's model artifact, by the name the trainer gives
        found = newest_job(trainer.url, "hammering")
        assert found == (job_id, f"{trainer.url}/api/jobs/{job_id}/artifacts/{job['artifact']}")
        downloaded = fetch_artifact(found[1])
        try:
            assert load_model(downloaded).info["model_id"] == "from-http"
        finally:
            Path(downloaded).unlink()
        svc.wait_ready(bus)
        bus.publish_set(3)
        assert bus.wait_error(3).model == "from-http"
        assert f"loading the model of job {job_id}" in svc.output()
    finally:
        trainer.stop()
