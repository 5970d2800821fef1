"""The simulator is one robot bridge: it passes the conformance suite of shared/BRIDGE.md."""

from __future__ import annotations

import subprocess

import pytest
from covgs_shared.bus import open_session, wait_alive
from covgs_shared.conformance import CheckOptions, run_checks

from ...conftest import RouterHandle, covgs_cmd

pytestmark = pytest.mark.slow


def test_sim_passes_the_bridge_conformance_suite(router: RouterHandle) -> None:
    sim = subprocess.Popen(
        covgs_cmd("sim", "--width", "160", "--height", "120", "--camera-rate", "10",
                  *router.args(robot="sim").to_argv()),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=router.env(), start_new_session=True,
    )
    try:
        s = open_session(router.args())
        try:
            assert wait_alive(s, router.args().keys(), "sim", timeout=90), "sim did not come up"
        finally:
            s.close()
        results = run_checks(router.args(), "sim", CheckOptions(service="sim"))
        failed = [f"{r.name}: {r.detail}" for r in results if not r.passed]
        assert not failed, failed
        by_name = {r.name: r for r in results}
        assert {"describe", "stop.ttl_expiry", "stop.controller_lost"} <= set(by_name), by_name
        # it watches controller tokens: stops on one's loss, ignores its late commands
        assert by_name["stop.controller_lost"].data["stopped_on"] == "liveliness"
        assert by_name["stop.late_command"].status == "PASS", by_name["stop.late_command"].detail
    finally:
        sim.terminate()
        try:
            sim.wait(15)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
