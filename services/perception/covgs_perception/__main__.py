"""``covgs perception`` / ``python -m covgs_perception``: the perception service."""

from __future__ import annotations

import argparse
import logging
import sys
import time

from covgs_shared.bus import Node, SessionArgs, add_session_args, run_forever

from covgs_perception.service import ModelLoader, Selector


def describe_cameras(node: Node) -> list[str] | None:
    """The robot's cameras from its ``describe`` answer (the bridge contract), if it answers.

    Knowing them up front matters in lockstep: the first frame set is the only one until a
    command follows it, so it cannot be spent on learning which cameras exist.
    """
    from covgs_shared.messages import RobotDescription

    try:
        answers = node.query(node.keys.describe, RobotDescription, timeout=2.0)
    except Exception:  # no bridge yet: learn the cameras from the traffic instead
        return None
    return [c.name for c in answers[0].cameras] if answers and answers[0].cameras else None


def loader_with(settings: dict[str, str]) -> ModelLoader:
    """A model loader that applies run-time settings (``--set``) to every model it loads,
    the first and each one the trainer announces later."""
    from covgs_perception.learn.model import load_model

    def load(path: str) -> Selector:
        model = load_model(path)
        model.set_run_time(**settings)
        return model

    return load


def main(argv: list[str] | None = None, prog: str = "covgs perception") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__)
    src = p.add_argument_group("model")
    src.add_argument("--model", help="model file (from `covgs train` or a trainer artifact)")
    src.add_argument("--trainer-url", help="take the newest SUCCEEDED model of the task from this trainer")
    src.add_argument("--token", default=None, help="trainer API token, when it requires one")
    src.add_argument("--wait-model", type=float, default=0.0,
                     help="with --trainer-url: seconds to keep asking for a first model (0: once)")
    p.add_argument("--task", default="hammering", help="task whose models this service serves")
    p.add_argument("--cameras", default="", help="comma-separated cameras of a frame set "
                   "(default: every camera seen in the first half second)")
    p.add_argument("--top-p", type=int, default=1, help="instances reported per constraint")
    p.add_argument("--overlay", action="store_true", help="publish the images with the selection drawn")
    p.add_argument("--no-follow-jobs", action="store_true",
                   help="do not switch to new models announced by the trainer")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a run-time setting of every model served (repeat): run_instances, "
                   "stick, run_lines... (see covgs eval selection)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for selection (default 1: the models are small, and more "
                        "threads than free cores make it many times slower)")
    add_session_args(p)
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("covgs.perception")

    if ns.threads < 1:
        p.error("--threads must be at least 1")
    import torch

    torch.set_num_threads(ns.threads)

    from covgs_perception.learn.model import ModelConfig, parse_settings, run_time_config
    from covgs_perception.service import PerceptionService, newest_job

    try:
        settings = parse_settings(ns.set)
        run_time_config(ModelConfig(), **settings)  # refuse a bad setting before starting
    except ValueError as e:
        p.error(str(e))

    node = Node("perception", SessionArgs.from_namespace(ns))
    cameras = [c for c in ns.cameras.split(",") if c] or describe_cameras(node)
    svc = PerceptionService(
        node, task=ns.task, cameras=cameras,
        overlay=ns.overlay, follow_jobs=not ns.no_follow_jobs, top_p=ns.top_p, token=ns.token,
        trainer_url=ns.trainer_url, loader=loader_with(settings),
    )
    try:
        if ns.model:
            svc.load(ns.model)
        elif ns.trainer_url:
            import httpx

            deadline = time.monotonic() + ns.wait_model
            while True:
                try:
                    found = newest_job(ns.trainer_url, ns.task, ns.token)
                except httpx.TransportError as e:  # not up yet: keep asking until the deadline
                    if time.monotonic() >= deadline:
                        raise
                    log.info("trainer not reachable yet (%s)", e)
                    found = None
                if found or time.monotonic() >= deadline:
                    break
                time.sleep(min(1.0, max(0.0, deadline - time.monotonic())))
            if found:
                log.info("loading the model of job %s from %s", *found)
                svc.load(found[1], job_id=found[0])
            else:
                log.warning("the trainer has no model for %s yet; waiting for a job to succeed", ns.task)
    except Exception as e:
        node.close()
        print(f"{prog}: cannot load a model: {e}", file=sys.stderr)
        return 1
    svc.start()
    node.ready(f"task {ns.task}")
    run_forever(node, before_close=svc.stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
