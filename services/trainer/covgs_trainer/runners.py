"""Where the training entry point is looked up: one place, so tests can swap it.

A runner is named ``module:function``. The function has the signature of
``covgs_perception.learn.train.train``::

    train(config, datasets, out, callbacks=None, checkpoint=None, resume=False) -> TrainResult

and its module provides ``TrainConfig`` (``from_dict`` raising ValueError that names the field,
``to_dict``) and ``TrainingStopped``; ``TrainCallbacks`` is used when the module has one.
``$COVGS_TRAINER_RUNNER`` (or ``covgs trainer --runner``) overrides the default, which is how
the tests inject a tiny deterministic runner.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

DEFAULT_RUNNER = "covgs_perception.learn.train:train"
#: task -> runner, for a task whose training is not the default one (none yet)
TASK_RUNNERS: dict[str, str] = {}
ENV_VAR = "COVGS_TRAINER_RUNNER"


class RunnerUnavailable(RuntimeError):
    pass


class HyperparameterError(ValueError):
    """Hyperparameters the runner's config refused; ``fields`` are the keys at fault (empty
    when the config's message names none)."""

    def __init__(self, message: str, fields: list[str]) -> None:
        super().__init__(message)
        self.fields = fields


def runner_spec(task: str, override: str | None = None) -> str:
    return override or os.environ.get(ENV_VAR) or TASK_RUNNERS.get(task, DEFAULT_RUNNER)


@dataclass(frozen=True)
class Runner:
    spec: str
    train: Callable[..., Any]
    module: Any

    @property
    def stopped_exception(self) -> type[BaseException]:
        exc = getattr(self.module, "TrainingStopped", None)
        return exc if isinstance(exc, type) and issubclass(exc, BaseException) else _NeverRaised

    def config(self, hyperparameters: Mapping[str, Any], task: str) -> Any:
        """The runner's config from the request; HyperparameterError names the field."""
        cls = getattr(self.module, "TrainConfig", None)
        if cls is None:
            raise RunnerUnavailable(f"{self.spec}: its module has no TrainConfig")
        values = dict(hyperparameters)
        fields = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
        if "task" in fields and values.setdefault("task", task) != task:
            raise HyperparameterError(
                f"task {values['task']!r} differs from the job's task {task!r}", ["task"])
        try:
            return cls.from_dict(values)
        except (ValueError, TypeError) as e:
            raise HyperparameterError(str(e), _fields_of(e, cls, values)) from e

    def config_dict(self, hyperparameters: Mapping[str, Any], task: str) -> dict[str, Any]:
        return dict(self.config(hyperparameters, task).to_dict())

    def callbacks(self, impl: Any) -> Any:
        """``impl``'s methods in the runner's TrainCallbacks (a dataclass of callables or a
        class with methods to override), or ``impl`` itself when there is none."""
        cls: Any = getattr(self.module, "TrainCallbacks", None)
        if cls is None:
            return impl
        names = ("on_progress", "on_metric", "on_log", "should_stop")
        if dataclasses.is_dataclass(cls):
            have = {f.name for f in dataclasses.fields(cls)}
            make: Any = cls
            return make(**{n: getattr(impl, n) for n in names if n in have})
        sub = type("WorkerCallbacks", (cls,), {n: staticmethod(getattr(impl, n)) for n in names})
        return sub()


class _NeverRaised(Exception):
    pass


def _fields_of(e: BaseException, cls: Any, values: Mapping[str, Any]) -> list[str]:
    field = getattr(e, "field", None)
    if isinstance(field, str) and field:
        return [field]
    text = str(e)
    # "TrainConfig.lr must be positive": the config names the field after its class name
    m = re.match(rf"\s*{re.escape(getattr(cls, '__name__', 'TrainConfig'))}\.(\w+)", text)
    if m:
        return [m.group(1)]
    named = [k for k in values if re.search(rf"(?<!\w){re.escape(k)}(?!\w)", text)]
    if named:  # unknown keys, or a message that quotes the keys it is about
        return sorted(named, key=list(values).index)
    # a TypeError from a comparison names nothing: find the key that fails on its own
    alone = []
    for k, v in values.items():
        try:
            cls.from_dict({k: v})
        except (ValueError, TypeError):
            alone.append(k)
    return alone


@lru_cache(maxsize=8)
def load_runner(spec: str) -> Runner:
    module_name, _, func = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
        fn = getattr(module, func)
    except (ImportError, AttributeError) as e:
        raise RunnerUnavailable(f"training runner {spec} is not available: {e}") from e
    if not callable(fn):
        raise RunnerUnavailable(f"training runner {spec} is not callable")
    return Runner(spec=spec, train=fn, module=module)
