"""``covgs demo``: the main job, end to end, through the real commands and services.

1. record the human demonstrations of hammers A, B and C in the simulator (``covgs demos
   record``);
2. start the live deployment (``covgs up``: router, trainer, simulator, perception);
3. submit a training job to the trainer over HTTP and follow its progress (``covgs jobs``);
4. watch perception pick up the new model by itself (the trainer announces the job on the bus);
5. evaluate the selection on the robot's random-motion evaluation videos of A to D (``covgs
   eval selection``), and the training labels against the sim's truth (``covgs eval labels``);
6. run robot trials with random grasps on A to D through sim, perception and controller
   processes in lockstep (``covgs eval trials``), learned and oracle errors (and the baselines
   when they are installed);
7. write the report (Markdown and HTML) and print the results table.

What does not need the model runs beside the training, in a thread of its own (:func:`run_beside`):
the evaluation videos, the baselines' data and model, and the oracle's and the baselines'
trials; and the selection's and the labels' evaluations run beside the learned trials. The
training runs on one core (the trainer's worker, one torch thread), as do the selection and a
trial's perception, and the machine this is made for has two.

Presets: ``quick`` (the default of ``make demo``: fewer, shorter demonstrations and fewer
training steps; still learned, never a shipped answer) and ``full`` (the paper's scale: 10
demonstrations per hammer, 5 evaluation videos, 10 trials per hammer).

This module only runs commands and speaks HTTP; it imports no service.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from covgs_shared.procs import covgs_argv as covgs
from covgs_shared.procs import free_port

HAMMERS_TRAIN = ("A", "B", "C")
HAMMERS_ALL = ("A", "B", "C", "D")


@dataclass(frozen=True)
class Preset:
    demos_per_hammer: int
    demo_frames: tuple[int, int]
    eval_videos: int
    eval_frames: tuple[int, int]
    trials: int
    bc_demos: int  # scripted robot demonstrations per training hammer, for behaviour cloning
    bc_epochs: int
    trial_size: tuple[int, int]  # camera resolution of the baselines' and oracle's trials
    max_sim_time: float  # simulated seconds a trial may take (success must come within 60)
    hyperparameters: dict[str, Any] = field(default_factory=dict)


DEMO_SIZE = (640, 480)  # the human demonstrations and evaluation videos (the recorder's default)

PRESETS = {
    "quick": Preset(demos_per_hammer=4, demo_frames=(60, 90), eval_videos=2, eval_frames=(60, 80),
                    trials=2, bc_demos=3, bc_epochs=4, trial_size=(320, 240), max_sim_time=15.0,
                    # 15 s of simulated time: the oracle converges in about 8 (3 of them exploring)
                    # a random 320 of a frame's features per step: 1.7x faster, more seed variance;
                    # one model, not the default ensemble (four): selection and the learned
                    # trials run 1.5x faster (with an ensemble of two the run took 15 min 43 s)
                    hyperparameters={"steps": 300, "frame_stride": 4, "train_keypoints": 320,
                                     "ensemble": 1}),
    "full": Preset(demos_per_hammer=10, demo_frames=(60, 180), eval_videos=5, eval_frames=(60, 180),
                   trials=10, bc_demos=10, bc_epochs=10, trial_size=(640, 480), max_sim_time=60.0,
                   hyperparameters={}),
}


class Stages:
    """Runs the steps, times them, keeps their logs."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.timing: list[tuple[str, float]] = []
        self.stopped = threading.Event()  # set: no further stage starts (the run has failed)
        self.suffix = ""  # after the stage names in the timing (see :meth:`beside`)

    def beside(self, suffix: str) -> Stages:
        """These stages for work run beside the main line: the same logs, timing and stop,
        their timing rows marked with ``suffix``."""
        other = copy.copy(self)
        other.suffix = suffix
        return other

    def say(self, text: str) -> None:
        # beside the main line, a line of its own: the training's progress bar redraws its
        # line without ending it
        lead = "\n" if self.suffix else ""
        print(f"{lead}[demo] {text}", flush=True)

    def run(self, name: str, argv: list[str], quiet: bool = True, check: bool = True) -> int:
        if self.stopped.is_set():
            raise RuntimeError(f"{name} not started: the run has stopped")
        log = self.logs / f"{name}.log"
        base = covgs()
        shown = ["covgs", *argv[len(base):]] if argv[:len(base)] == base else argv
        self.say(f"{name}: {shlex.join(shown)}")
        t0 = time.monotonic()
        with log.open("w") as f:
            if quiet:
                rc = subprocess.call(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            else:
                rc = subprocess.call(argv, stdin=subprocess.DEVNULL)
        dt = time.monotonic() - t0
        self.timing.append((name + self.suffix, dt))
        if rc != 0 and check:
            tail = log.read_text()[-2000:] if quiet else ""
            raise RuntimeError(f"{name} failed with code {rc} after {dt:.0f}s; log {log}\n{tail}")
        return rc


T = TypeVar("T")


@contextmanager
def run_beside(st: Stages, fn: Callable[[], T]) -> Iterator[Future[T]]:
    """``fn`` run in a thread beside the main stages; its future's ``result()`` gives its
    result or raises its error. Leaving the block on an error stops ``st``'s further stages
    and waits for the one running, so that no stage outlives the run."""
    with ThreadPoolExecutor(1, thread_name_prefix="demo-beside") as pool:
        future = pool.submit(fn)
        try:
            yield future
        except BaseException:
            st.stopped.set()
            raise


def _dataset_ready(path: Path, episodes: int, **recorded: Any) -> bool:
    """A dataset of ``episodes`` episodes is at ``path``, recorded with the settings
    ``recorded`` (keys of the recorder's info, e.g. ``vary_demonstrator=True``)."""
    info = path / "meta" / "info.json"
    if not info.exists():
        return False
    try:
        meta = json.loads(info.read_text())
        made = meta.get("covgs", {}).get("info", {})
        return (int(meta.get("total_episodes", -1)) == episodes
                and all(made.get(k, False) == v for k, v in recorded.items()))
    except (ValueError, OSError, AttributeError):
        return False


def record_human(st: Stages, preset: Preset, data: Path, seed: int) -> list[Path]:
    human = []
    for i, h in enumerate(HAMMERS_TRAIN):
        d = data / f"human-{h}"
        # (recorded with one demonstrator before session 12: recorded again)
        if not _dataset_ready(d, preset.demos_per_hammer, vary_demonstrator=True):
            _clear(d)
            st.run(f"record-human-{h}", covgs(
                "demos", "record", "--hammer", h, "--episodes", str(preset.demos_per_hammer),
                "--out", str(d), "--seed", str(seed + 100 * i), "--vary-demonstrator",
                "--min-frames", str(preset.demo_frames[0]), "--max-frames", str(preset.demo_frames[1]),
                "--width", str(DEMO_SIZE[0]), "--height", str(DEMO_SIZE[1])))
        human.append(d)
    return human


def record_eval(st: Stages, preset: Preset, data: Path, seed: int) -> list[Path]:
    robot = []
    for i, h in enumerate(HAMMERS_ALL):
        d = data / f"eval-{h}"
        if not _dataset_ready(d, preset.eval_videos):
            _clear(d)
            st.run(f"record-eval-{h}", covgs(
                "demos", "record", "--robot", "--random-motion", "--hammer", h,
                "--episodes", str(preset.eval_videos), "--out", str(d), "--seed", str(seed + 7000 + 100 * i),
                "--min-frames", str(preset.eval_frames[0]), "--max-frames", str(preset.eval_frames[1]),
                "--width", str(DEMO_SIZE[0]), "--height", str(DEMO_SIZE[1])))
        robot.append(d)
    return robot


def prepare_baselines(st: Stages, preset: Preset, out: Path, seed: int) -> list[tuple[str, list[str]]]:
    """The paper's baselines: one recorded robot trajectory per hammer (replayed whatever the
    grasp), and behaviour cloning trained on scripted robot demonstrations of A, B and C."""
    trajs = out / "baselines" / "trajectories"
    trajs.mkdir(parents=True, exist_ok=True)
    for h in HAMMERS_ALL:
        f = trajs / f"traj_{h}.json"
        if not f.exists():
            st.run(f"record-trajectory-{h}", covgs("baseline", "record-trajectory", "--hammer", h,
                                                   "--out", str(f)))
    bc_data = []
    for i, h in enumerate(HAMMERS_TRAIN):
        d = out / "data" / f"robot-{h}"
        if not _dataset_ready(d, preset.bc_demos):
            _clear(d)
            st.run(f"record-robot-{h}", covgs(
                "demos", "record", "--robot", "--hammer", h, "--episodes", str(preset.bc_demos),
                "--out", str(d), "--seed", str(seed + 9000 + 100 * i),
                "--width", str(preset.trial_size[0]), "--height", str(preset.trial_size[1])))
        bc_data.append(str(d))
    bc_model = out / "baselines" / "bc.pt"
    if not bc_model.exists():
        st.run("train-bc", covgs("baseline", "bc-train", "--dataset", *bc_data, "--out", str(bc_model),
                                 "--epochs", str(preset.bc_epochs)))
    return [("replay", ["--method", "replay", f"--method-arg=--trajectory={trajs}/traj_{{hammer}}.json"]),
            ("bc", ["--method", "bc", f"--method-arg=--model={bc_model}"])]


def run_trials(st: Stages, preset: Preset, out: Path, name: str, extra: list[str], trials: int,
               seed: int) -> Path | None:
    """``covgs eval trials`` of one method on A to D -> its record, or None when a baseline's
    run failed (the learned and oracle runs must not fail: an error)."""
    # the learned system sees the resolution it learned from (the demonstrations')
    w, h = DEMO_SIZE if name == "learned" else preset.trial_size
    j = out / f"trials-{name}.json"
    argv = covgs("eval", "trials", *extra, "--hammers", ",".join(HAMMERS_ALL),
                 "--trials", str(trials), "--seed", str(seed + 500), "--json", str(j),
                 f"--sim-arg=--width={w}", f"--sim-arg=--height={h}",
                 "--max-sim-time", str(preset.max_sim_time),
                 "--log-dir", str(st.logs / f"trials-{name}"))
    rc = st.run(f"trials-{name}", argv, check=name in ("learned", "oracle"))
    return j if rc == 0 else None


def beside_training(st: Stages, preset: Preset, out: Path, seed: int, trials: int,
                    baselines: bool) -> tuple[list[Path], list[Path]]:
    """What needs no model, run while it trains: the evaluation videos, then the oracle's
    and (with ``baselines``) the baselines' trials. -> (evaluation videos, trial records)."""
    t0 = time.monotonic()
    robot = record_eval(st, preset, out / "data", seed)
    methods = [("oracle", ["--errors", "oracle"])]
    if baselines:
        methods += prepare_baselines(st, preset, out, seed)
    records = [run_trials(st, preset, out, name, extra, trials, seed) for name, extra in methods]
    st.timing.append(("beside-train, all of it", time.monotonic() - t0))
    return robot, [r for r in records if r is not None]


def _clear(path: Path) -> None:
    import shutil

    if path.exists():
        shutil.rmtree(path)


def compose_text(endpoint: str, root: str, trainer_port: int, trainer_dir: Path) -> str:
    url = f"http://127.0.0.1:{trainer_port}"
    flags = f"--connect {endpoint} --no-multicast-scouting --root {root}"
    return f"""# written by `covgs demo`: the live deployment of the main job
root: {root}
grace: 10
zenoh: {{connect: [{endpoint}], no_multicast_scouting: true}}
services:
  router:
    command: covgs router --listen {endpoint} --no-multicast-scouting --root {root}
    restart: on-failure
  trainer:
    command: covgs trainer --port {trainer_port} --data-dir {trainer_dir} --workers 1 {flags}
    depends_on: [router]
    restart: on-failure
  sim:
    command: covgs sim --camera-rate 2 --width 320 --height 240 {flags}
    depends_on: [router]
    restart: on-failure
  perception:
    command: covgs perception --trainer-url {url} --task hammering {flags}
    depends_on: [router, trainer]
    restart: on-failure
"""


class Deployment:
    """``covgs up`` of the demo's compose file, in the background."""

    def __init__(self, st: Stages, compose: Path) -> None:
        self.st = st
        self.compose = compose
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Deployment:
        log = (self.st.logs / "services.log").open("wb")
        self.proc = subprocess.Popen(covgs("up", str(self.compose)), stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __exit__(self, *exc: object) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)  # the launcher stops the services in order
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def wait_http(url: str, timeout: float, dep: Deployment) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not dep.alive():
            raise RuntimeError("the deployment stopped; see logs/services.log")
        try:
            if httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"the trainer did not answer at {url} within {timeout:.0f}s")


def perception_model(endpoint: str, root: str) -> str:
    """The model the live perception service reports serving ('' when none)."""
    out = subprocess.run(covgs("status", "--json", "--connect", endpoint, "--no-multicast-scouting",
                               "--root", root, "--wait", "1.2"),
                         capture_output=True, text=True, timeout=60)
    try:
        rows = json.loads(out.stdout or "[]")
    except ValueError:
        return ""
    for r in rows:
        if r["service"] == "perception" and str(r.get("detail", "")).startswith("model "):
            return str(r["detail"])[len("model "):]
    return ""


def main(argv: list[str] | None = None, prog: str = "covgs demo") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    ap.add_argument("--out", default="runs/demo", help="where data, models, logs and the report go")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=None, help="trials per hammer (default: the preset's)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="training hyperparameter (repeatable)")
    ap.add_argument("--skip-baselines", action="store_true", help="only the learned and oracle systems")
    ns = ap.parse_args(argv)
    preset = PRESETS[ns.preset]
    out = Path(ns.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    st = Stages(out)
    t_start = time.monotonic()
    trials = ns.trials or preset.trials
    try:
        human = record_human(st, preset, out / "data", ns.seed)
        port = free_port()
        endpoint, root = f"tcp/127.0.0.1:{port}", f"demo{port}"
        trainer_port = free_port()
        url = f"http://127.0.0.1:{trainer_port}"
        compose = out / "compose.yaml"
        compose.write_text(compose_text(endpoint, root, trainer_port, out / "trainer"))
        model = out / "model.pt"
        sets = [a for kv in (ns.set or []) for a in ("--set", kv)]
        for k, v in preset.hyperparameters.items():
            if not any(s.startswith(f"{k}=") for s in ns.set):
                sets += ["--set", f"{k}={v}"]
        side_st = st.beside(" (beside train)")
        with run_beside(st, lambda: beside_training(side_st, preset, out, ns.seed, trials,
                                                not ns.skip_baselines)) as side:
            st.say(f"starting the live deployment ({compose}); logs in {st.logs}")
            t0 = time.monotonic()
            with Deployment(st, compose) as dep:
                wait_http(url, 120, dep)
                st.timing.append(("start-services", time.monotonic() - t0))
                st.run("train", covgs("jobs", "--url", url, "submit", "--task", "hammering",
                                      "--submission-id", f"demo-{ns.seed}-{ns.preset}", "--wait",
                                      "--dataset", *map(str, human), *sets), quiet=False)
                job_id = _job_id(url)
                st.run("fetch-model", covgs("jobs", "--url", url, "artifact", job_id, "--out",
                                            str(model)))
                t1 = time.monotonic()
                served = ""
                while time.monotonic() - t1 < 120 and not served:
                    served = perception_model(endpoint, root)
                st.timing.append(("perception-pickup", time.monotonic() - t1))
                st.say(f"perception serves model {served or '(none: see logs/services.log)'}")
                job_url = f"{url}/api/jobs/{job_id}"
                job = _get_json(job_url)
                _write_json(out / "job.json", job)
                _write_json(out / "job_metrics.json", _get_json(f"{job_url}/metrics"))
            robot, other_trials = side.result()
        sel_json, labels_json = out / "selection.json", out / "labels.json"
        sel_st = st.beside(" (beside the learned trials)")

        def evaluations() -> None:
            # one torch thread: the learned trials' perception has the other core
            sel_st.run("eval-selection", covgs(
                "eval", "selection", "--model", str(model), "--videos", *map(str, robot),
                "--json", str(sel_json), "--threads", "1"))
            # the training's own preparation is cached: this reads it again (seconds)
            sel_st.run("eval-labels", covgs("eval", "labels", "--dataset", *map(str, human),
                                            *sets, "--json", str(labels_json)), check=False)

        with run_beside(st, evaluations) as selection:
            learned = run_trials(st, preset, out, "learned",
                                 ["--errors", "perception", "--model", str(model)], trials,
                                 ns.seed)
            selection.result()
        trial_jsons = [j for j in (learned, *other_trials) if j is not None]
        st.timing.append(("total", time.monotonic() - t_start))
        from covgs_shared.report import write_report

        report = write_report(out, selection=sel_json, trials=trial_jsons, timing=st.timing,
                              job=out / "job.json", served_model=served, preset=ns.preset,
                              labels=labels_json)
        print(report.read_text() if report.suffix == ".md" else "")
        st.say(f"report: {report} and {report.with_suffix('.html')}")
        return 0
    except RuntimeError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1


def _get_json(url: str) -> Any:
    import httpx

    r = httpx.get(url, timeout=10.0)
    r.raise_for_status()
    return r.json()


def _job_id(url: str) -> str:
    body = _get_json(f"{url}/api/jobs")
    jobs = body["jobs"] if isinstance(body, dict) else body
    if not jobs:
        raise RuntimeError("the trainer lists no job")
    newest = max(jobs, key=lambda j: j.get("created") or 0)
    if newest.get("status") != "SUCCEEDED":
        raise RuntimeError(f"training job {newest.get('job_id')} ended {newest.get('status')}: "
                           f"{newest.get('message')}")
    return str(newest["job_id"])


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, default=str))


if __name__ == "__main__":
    sys.exit(main())
