"""The conformance suite against the reference bridge: it passes, and each broken variant fails
on the rule it breaks (and only there)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from covgs_shared import conformance
from covgs_shared.bus import open_session, wait_alive
from covgs_shared.conformance import CheckOptions, run_checks

from ..conftest import RouterHandle, covgs_cmd

REFERENCE = Path(__file__).with_name("reference_bridge.py")


class Bridge:
    def __init__(self, router: RouterHandle, robot: str, fault: str = "none") -> None:
        self.robot = robot
        self.proc = subprocess.Popen(
            [sys.executable, str(REFERENCE), "--fault", fault, *router.args(robot).to_argv()],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        session = open_session(router.args())
        try:
            if not wait_alive(session, router.args().keys(), "reference_bridge", timeout=20):
                self.stop()
                raise RuntimeError(f"reference bridge did not come up: {self.output()}")
        finally:
            session.close()

    def output(self) -> str:
        if self.proc.poll() is None:
            return "(still running)"
        return self.proc.stdout.read().decode() if self.proc.stdout else ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def bridge_factory(router: RouterHandle) -> Iterator:  # type: ignore[type-arg]
    started: list[Bridge] = []

    def start(robot: str = "ref", fault: str = "none") -> Bridge:
        b = Bridge(router, robot, fault)
        started.append(b)
        return b

    yield start
    for b in started:
        b.stop()


def by_name(results: list[conformance.CheckResult]) -> dict[str, conformance.CheckResult]:
    return {r.name: r for r in results}


def test_reference_bridge_passes_the_cli_suite(router: RouterHandle, bridge_factory) -> None:  # type: ignore[no-untyped-def]
    bridge_factory("ref")
    proc = subprocess.run(
        covgs_cmd("bridge", "check", "--json", "--service", "reference_bridge",
                  *router.args("ref").to_argv()),
        capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(proc.stdout)
    results = {r["name"]: r for r in report["results"]}
    assert report["passed"] is True and report["robot"] == "ref"
    assert {r["status"] for r in results.values()} == {"PASS"}
    expected = {"alive", "describe", "joint_state.rate", "joint_state.stamps",
                "camera.cam0.rate", "camera.cam0.image", "stop.ttl_expiry",
                "stop.controller_lost", "stop.late_command", "commands.malformed"}
    assert set(results) == expected
    assert results["joint_state.rate"]["data"]["rate_hz"] >= 80
    ttl = results["stop.ttl_expiry"]["data"]
    # the reference bridge stops on expiry: not before the ttl, not after ttl + margin
    assert 0.2 <= ttl["stop_latency_s"] <= ttl["budget_s"]
    # ...and on the controller's token going away, long before the 1 s ttl
    assert results["stop.controller_lost"]["data"]["stopped_on"] == "liveliness"


def test_bridge_ignoring_ttl_fails(router: RouterHandle, bridge_factory) -> None:  # type: ignore[no-untyped-def]
    bridge_factory("broken", fault="ignore-ttl")
    results = by_name(run_checks(router.args(), "broken"))
    assert results["stop.ttl_expiry"].status == "FAIL"
    assert "still moving" in results["stop.ttl_expiry"].detail
    assert results["stop.controller_lost"].status == "FAIL"
    # everything else about this bridge is fine: the failure is attributed, not collateral
    for name in ("alive", "describe", "joint_state.rate", "joint_state.stamps",
                 "camera.cam0.rate", "camera.cam0.image"):
        assert results[name].status == "PASS", results[name]


def test_cli_exit_code_and_table_on_failure(router: RouterHandle, bridge_factory, capsys) -> None:  # type: ignore[no-untyped-def]
    bridge_factory("broken", fault="ignore-ttl")
    rc = conformance.main(["check", "--only", "stop_ttl", *router.args("broken").to_argv()])
    out = capsys.readouterr().out
    assert rc == 1
    assert "stop.ttl_expiry" in out and "FAIL" in out and "1/2 passed" in out


def test_slow_joint_states_fail_the_rate(router: RouterHandle, bridge_factory) -> None:  # type: ignore[no-untyped-def]
    bridge_factory("slow", fault="slow")
    results = by_name(run_checks(router.args(), "slow", only=["joint_state"]))
    assert results["joint_state.rate"].status == "FAIL"
    assert results["joint_state.rate"].data["rate_hz"] < 30
    assert results["joint_state.stamps"].status == "PASS"


def test_intrinsics_disagreeing_with_describe_fail(router: RouterHandle, bridge_factory) -> None:  # type: ignore[no-untyped-def]
    bridge_factory("badk", fault="bad-describe")
    results = by_name(run_checks(router.args(), "badk", only=["cameras"]))
    assert results["camera.cam0.image"].status == "FAIL"
    assert "K differs" in results["camera.cam0.image"].detail
    assert results["camera.cam0.rate"].status == "PASS"


def test_raw_images_without_their_distortion_fail(router: RouterHandle, bridge_factory) -> None:  # type: ignore[no-untyped-def]
    """describe states a distorted lens, the images say nothing: a consumer would take them for
    undistorted ones."""
    bridge_factory("nodist", fault="undeclared-dist")
    results = by_name(run_checks(router.args(), "nodist", only=["cameras"]))
    assert results["camera.cam0.image"].status == "FAIL"
    assert "dist differs" in results["camera.cam0.image"].detail
    assert "K differs" not in results["camera.cam0.image"].detail


def test_strict_liveliness_catches_a_bridge_that_waits_for_ttl(router: RouterHandle, bridge_factory) -> None:  # type: ignore[no-untyped-def]
    bridge_factory("deaf", fault="ignore-controller")
    opt = CheckOptions(long_ttl=0.8)
    lenient = by_name(run_checks(router.args(), "deaf", opt, only=["stop_controller"]))
    assert lenient["stop.controller_lost"].status == "PASS"
    assert lenient["stop.controller_lost"].data["stopped_on"] == "ttl"
    opt.strict_liveliness = True
    # a bridge that does not watch tokens cannot be asked about late commands
    assert lenient["stop.late_command"].status == "SKIP"
    strict = by_name(run_checks(router.args(), "deaf", opt, only=["stop_controller"]))
    assert strict["stop.controller_lost"].status == "FAIL"


def test_a_bridge_obeying_a_lost_controllers_late_commands_fails(router: RouterHandle, bridge_factory) -> None:  # type: ignore[no-untyped-def]
    bridge_factory("late", fault="obey-late")
    results = by_name(run_checks(router.args(), "late", only=["stop_controller", "malformed"]))
    # it stops on the token, so the stop check passes; what it does next is the fault
    assert results["stop.controller_lost"].status == "PASS"
    assert results["stop.controller_lost"].data["stopped_on"] == "liveliness"
    assert results["stop.late_command"].status == "FAIL"
    assert "after its token was deleted" in results["stop.late_command"].detail
    # the check stopped the arm again: the next check found it at rest, and passed
    assert results["commands.malformed"].status == "PASS", results["commands.malformed"]


def test_no_bridge_fails_fast(router: RouterHandle) -> None:
    results = run_checks(router.args(), "nobody", only=["alive", "describe"])
    assert [(r.name, r.status) for r in results] == [("alive", "FAIL"), ("describe", "FAIL")]


def test_describe_problems_are_named() -> None:
    from covgs_shared.messages import CameraInfo, RobotDescription

    d = RobotDescription(robot="x", joint_names=["a", "a"], lower=[1.0, 0.0], upper=[0.0, 1.0],
                         max_velocity=[1.0, 0.0], joint_state_rate_hz=0.0,
                         cameras=[CameraInfo(name="c", width=10, height=10,
                                             K=[[5, 0, 50], [0, 5, 5], [0, 0, 1]],
                                             dist=[0.0, 0.0, 0.0])])
    problems = " | ".join(conformance._describe_problems(d, "y"))
    for fragment in ("not 'y'", "duplicate joint names", "lower > upper", "max_velocity must",
                     "joint_state_rate_hz", "not a pinhole", "3 distortion coefficients"):
        assert fragment in problems
