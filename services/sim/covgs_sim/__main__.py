"""``python -m covgs_sim`` / ``covgs sim``: the simulator service (see covgs_sim.service)."""

from __future__ import annotations

import sys

from covgs_sim.service import main

if __name__ == "__main__":
    sys.exit(main())
