"""Command safety logic that every robot bridge shares (BRIDGE.md rule 5). Pure: no bus.

Zenoh does not order a liveliness token's deletion after the last data its session sent: on
busy cores a crashed controller's last command often arrives *after* its token went away. A
bridge that obeyed it would move a dead controller's arm for a whole ttl, and a lockstep
simulator would step a frame with it, possibly into the next trial. :class:`LostControllers`
remembers which controllers are gone, so that their late commands can be refused.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

# Instance ids are unique per controller run, so a bounded memory of the latest ones suffices.
LOST_MEMORY = 256


class LostControllers:
    """The controller instances whose liveliness token was deleted and not put again.

    Thread-safe: tokens arrive on zenoh's callback threads, commands on others.
    """

    def __init__(self, memory: int = LOST_MEMORY) -> None:
        if memory < 1:
            raise ValueError(f"memory must be >= 1, got {memory}")
        self.memory = int(memory)
        self._lost: OrderedDict[str, None] = OrderedDict()
        self._lock = threading.Lock()

    def lost(self, instance: str) -> bool:
        """Record that ``instance``'s token went; False for an empty id (nothing recorded)."""
        if not instance:
            return False
        with self._lock:
            self._lost[instance] = None
            self._lost.move_to_end(instance)
            while len(self._lost) > self.memory:
                self._lost.popitem(last=False)
        return True

    def seen(self, instance: str) -> None:
        """``instance``'s token is (back) up: its commands count again."""
        with self._lock:
            self._lost.pop(instance, None)

    def __contains__(self, source: object) -> bool:
        """Whether a command with this ``source`` is from a controller that is gone. An empty
        source (a sender that names none) is never refused."""
        if not isinstance(source, str) or not source:
            return False
        with self._lock:
            return source in self._lost

    def __len__(self) -> int:
        with self._lock:
            return len(self._lost)
