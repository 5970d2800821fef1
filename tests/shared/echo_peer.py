"""A separate process for bus tests: decodes what arrives under ``<root>/in/**`` with a typed
subscriber and republishes it re-encoded under ``<root>/out/<rest>``.

Run: python echo_peer.py SCHEMA|any --connect ENDPOINT --root ROOT --no-multicast-scouting
With a schema (e.g. covgs.JointState/1) it subscribes with that type only, so payloads of other
types count as malformed; its Status heartbeat (service ``echo``) reports the counters.
"""

from __future__ import annotations

import argparse
import sys

from covgs_shared import messages  # noqa: F401  (registers the types)
from covgs_shared.bus import Node, SessionArgs, add_session_args, run_forever
from covgs_shared.wire import Message, encode, schema_registry


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("schema")
    add_session_args(p)
    ns = p.parse_args(argv)
    args = SessionArgs.from_namespace(ns)
    node = Node("echo", args, instance="peer", status_period=0.2)
    root = node.keys.root
    cls = Message if ns.schema == "any" else schema_registry()[ns.schema]

    def on_msg(msg: Message, key: str) -> None:
        rest = key[len(f"{root}/in/"):]
        node.session.put(f"{root}/out/{rest}", encode(msg))

    node.subscribe(f"{root}/in/**", cls, on_msg)
    node.ready()
    run_forever(node)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
