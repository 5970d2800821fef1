"""``covgs trainer``: the training REST service."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from covgs_shared.bus import SessionArgs, add_session_args

from covgs_trainer.config import DEFAULT_HOST, DEFAULT_PORT, TrainerConfig

TOKEN_ENV = "COVGS_TRAINER_TOKEN"


def parse(argv: list[str], prog: str) -> TrainerConfig:
    p = argparse.ArgumentParser(prog=prog, description=(
        "Serve training jobs over HTTP (OpenAPI at /docs). Jobs run in worker processes; records, "
        "logs, metrics and models are kept in --data-dir."))
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="address to bind (default loopback; any other needs --token)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    p.add_argument("--data-dir", type=Path,
                   default=Path(os.environ.get("COVGS_TRAINER_DATA", "~/.covgs/trainer")).expanduser(),
                   help="job records, logs and artifacts (default $COVGS_TRAINER_DATA or "
                        "~/.covgs/trainer)")
    p.add_argument("--workers", type=int, default=1, help="jobs that run at once; more wait")
    p.add_argument("--token", default=os.environ.get(TOKEN_ENV),
                   help=f"bearer token every /api request must carry (default ${TOKEN_ENV})")
    p.add_argument("--runner", default=None,
                   help="training entry point module:function (default $COVGS_TRAINER_RUNNER "
                        "or covgs_perception.learn.train:train)")
    p.add_argument("--stop-grace", type=float, default=30.0,
                   help="seconds a job gets to checkpoint after a stop before it is killed")
    p.add_argument("--instance", default=None, help="instance name on the bus")
    p.add_argument("--no-bus", action="store_true", help="serve HTTP only, without zenoh")
    add_session_args(p, robot=False)
    ns = p.parse_args(argv)
    try:
        return TrainerConfig(
            data_dir=ns.data_dir, host=ns.host, port=ns.port, workers=ns.workers,
            token=ns.token or None, runner=ns.runner, stop_grace=ns.stop_grace,
            bus=None if ns.no_bus else SessionArgs.from_namespace(ns), instance=ns.instance,
        )
    except ValueError as e:
        p.error(str(e))
        raise  # unreachable: error() exits


def main(argv: list[str] | None = None, prog: str = "covgs trainer") -> int:
    config = parse(list(sys.argv[1:] if argv is None else argv), prog)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import uvicorn

    from covgs_trainer.announce import Announcer, BusAnnouncer, NullAnnouncer
    from covgs_trainer.api import create_app
    from covgs_trainer.service import TrainerService

    config.data_dir.mkdir(parents=True, exist_ok=True)
    svc = TrainerService(config)
    announcer: Announcer = NullAnnouncer()
    if config.bus is not None:
        announcer = BusAnnouncer(config.bus, config.instance, lambda: svc.store.list_jobs())
    svc.announcer = announcer
    app = create_app(svc)
    logging.getLogger("covgs.trainer").info(
        "serving on http://%s:%d (data in %s, %d worker%s%s)", config.host, config.port,
        config.data_dir, config.workers, "" if config.workers == 1 else "s",
        ", token required" if config.token else "")
    uvicorn.run(app, host=config.host, port=config.port, log_level="warning")
    return 0


if __name__ == "__main__":
    sys.exit(main())
