"""What a trainer instance is told to do, checked before anything starts."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass, field
from pathlib import Path

from covgs_shared.bus import SessionArgs

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        # a host name other than localhost may resolve to anything: treat it as exposed
        return False


@dataclass
class TrainerConfig:
    data_dir: Path
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    workers: int = 1
    token: str | None = None
    #: ``module:function`` of the training entry point; None means the registry's default.
    runner: str | None = None
    #: zenoh session; None runs without the bus.
    bus: SessionArgs | None = field(default_factory=SessionArgs)
    instance: str | None = None
    #: seconds a worker gets to save a checkpoint and exit after a stop request
    stop_grace: float = 30.0

    def __post_init__(self) -> None:
        # absolute: workers run in their job folder
        self.data_dir = Path(self.data_dir).expanduser().resolve()
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {self.port}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if self.stop_grace <= 0:
            raise ValueError(f"stop_grace must be positive, got {self.stop_grace}")
        if self.token is not None and not self.token.strip():
            raise ValueError("token must not be empty")
        if not is_loopback(self.host) and not self.token:
            raise ValueError(
                f"host {self.host!r} is reachable from other machines: binding it needs a token "
                "(--token or $COVGS_TRAINER_TOKEN), which every /api request must then carry"
            )
        if self.runner is not None and ":" not in self.runner:
            raise ValueError(f"runner must be module:function, got {self.runner!r}")
