"""The ``covgs`` command. Each subcommand lives in the package that owns it and is imported
only when used, so ``covgs status`` does not pay for importing torch."""

from __future__ import annotations

import importlib
import sys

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
    "eval": ("covgs_shared.evalcli:main", "evaluate selection or robot trials"),
    "controller": ("covgs_controller.__main__:main", "run the UVS controller service"),
    "trainer": ("covgs_trainer.__main__:main", "run the trainer REST service"),
    "jobs": ("covgs_trainer.client:main", "submit and follow training jobs over HTTP"),
    "bench": ("covgs_shared.benchcli:main", "run a benchmark and print its figures"),
}


def _usage() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = ["usage: covgs COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "covgs COMMAND --help shows a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"covgs: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    target, _ = COMMANDS[name]
    module, func = target.split(":")
    try:
        fn = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as e:
        print(f"covgs {name}: not available in this install ({e})", file=sys.stderr)
        return 2
    rc = fn(rest, prog=f"covgs {name}")
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
