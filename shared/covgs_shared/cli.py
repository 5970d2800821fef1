"""The ``covgs`` command. Each subcommand lives in the package that owns it and is imported
only when used, so ``covgs status`` does not pay for importing torch."""

from __future__ import annotations

import importlib
import os
import sys

#: the exit status of a command whose reader went away (``covgs model info M | head``), as
#: for a process that SIGPIPE ended: 128 + 13
EXIT_BROKEN_PIPE = 141

#: subcommand -> ("module:function", one-line help). The function takes (argv, prog).
COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("covgs_shared.launcher:main", "start the services of a compose file"),
    "status": ("covgs_shared.tools:status_main", "list live services and their counters"),
    "echo": ("covgs_shared.tools:echo_main", "print decoded messages (or their rate) on a key"),
    "router": ("covgs_shared.tools:router_main", "run a zenoh router for the services to meet at"),
    "sim": ("covgs_sim.__main__:main", "run the simulator service"),
    "demos": ("covgs_sim.demos:main", "record demonstration and evaluation videos"),
    "perception": ("covgs_perception.__main__:main", "run the perception service"),
    "train": ("covgs_perception.learn.cli:train_main", "train a task function locally"),
    "model": ("covgs_perception.learn.model_cli:main", "show a model file, or merge model files"),
    "cache": ("covgs_perception.learn.cache_cli:main", "list or prune the training preparation cache"),
    "eval": ("covgs_shared.cli:eval_main", "evaluate selection or robot trials"),
    "controller": ("covgs_controller.__main__:main", "run the UVS controller service"),
    "trainer": ("covgs_trainer.__main__:main", "run the trainer REST service"),
    "jobs": ("covgs_trainer.client:main", "submit and follow training jobs over HTTP"),
    "bench": ("covgs_shared.cli:bench_main", "run a benchmark and print its figures"),
    "bridge": ("covgs_shared.conformance:main", "check a robot bridge against the contract"),
    "camera-bridge": ("covgs_camera_bridge.__main__:main", "publish an OpenCV video source"),
    "camera-extrinsics": ("covgs_camera_bridge.extrinsics:main",
                          "a camera's pose from an image of a chessboard"),
    "ros2-bridge": ("covgs_ros2_bridge.__main__:main", "connect covgs to a ROS 2 robot"),
    "baseline": ("covgs_baselines.__main__:main", "trajectory replay and behaviour cloning baselines"),
    "demo": ("covgs_shared.demo:main", "the main job: record, train, serve, run trials, report"),
}

#: second-level dispatch for `covgs eval NAME` and `covgs bench NAME`.
EVALS: dict[str, tuple[str, str]] = {
    "selection": ("covgs_perception.learn.evaluate:selection_main", "Acc/ConAcc of selection on videos"),
    "trials": ("covgs_controller.trials:main", "robot trials with random grasps"),
    "budget-replay": ("covgs_controller.budget_replay:main",
                      "the controller's --budget replayed on trial records made without it"),
    "compare": ("covgs_controller.compare:main", "two sets of trial records, paired by grasp"),
    "labels": ("covgs_perception.learn.label_report:labels_main",
               "the demonstrations' training labels against the truth"),
    "self-mask": ("covgs_perception.learn.self_mask_eval:main",
                  "selection with and without the robot's self mask, on the eval motions"),
}
BENCHES: dict[str, tuple[str, str]] = {
    "sim": ("covgs_sim.bench:main", "camera publication rate of the simulator"),
    "selection": ("covgs_perception.learn.bench:main", "selection frames/s against N keypoints"),
    "training": ("covgs_perception.learn.bench:training_main", "full CoVGS-IL training time"),
    "perception": ("covgs_perception.bench:main", "image-to-error latency of the live service"),
}


def _usage() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = ["usage: covgs COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "covgs COMMAND --help shows a command's options."]
    return "\n".join(lines)


def _dispatch(table: dict[str, tuple[str, str]], argv: list[str], prog: str) -> int:
    width = max(len(c) for c in table)
    usage = "\n".join([f"usage: {prog} NAME [ARGS...]", "", "names:"]
                      + [f"  {n:<{width}}  {h}" for n, (_, h) in table.items()])
    if not argv or argv[0] in ("-h", "--help"):
        print(usage)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in table:
        print(f"{prog}: unknown name {name!r}\n\n{usage}", file=sys.stderr)
        return 2
    module, func = table[name][0].split(":")
    try:
        fn = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as e:
        print(f"{prog} {name}: not available in this install ({e})", file=sys.stderr)
        return 2
    try:
        return int(fn(rest, prog=f"{prog} {name}") or 0)
    except BrokenPipeError:  # the reader stopped reading: nothing went wrong here
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except ConnectionError as e:  # no router reachable: a message, not a traceback
        print(f"{prog} {name}: {e}", file=sys.stderr)
        return 1


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit does not raise again (the
    Python documentation's recipe for SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # no file descriptor (a captured stdout)
        pass


def eval_main(argv: list[str], prog: str = "covgs eval") -> int:
    return _dispatch(EVALS, argv, prog)


def bench_main(argv: list[str], prog: str = "covgs bench") -> int:
    return _dispatch(BENCHES, argv, prog)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    return _dispatch(COMMANDS, argv, "covgs")


if __name__ == "__main__":
    sys.exit(main())
