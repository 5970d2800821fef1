import pytest
from covgs_shared.keys import Keys


def test_default_layout():
    k = Keys()
    assert k.image("left") == "covgs/sim/camera/left/image"
    assert k.joint_state == "covgs/sim/joint_state"
    assert k.cmd_joint_velocity == "covgs/sim/cmd/joint_velocity"
    assert k.perception_error == "covgs/sim/perception/error"
    assert k.controller_state == "covgs/sim/controller/state"
    assert k.sim_truth == "covgs/sim/sim/truth"
    assert k.job_status("j1") == "covgs/trainer/jobs/j1/status"
    assert k.alive("sim", "x1") == "covgs/alive/sim/x1"


def test_root_and_robot_are_configurable(monkeypatch):
    monkeypatch.setenv("COVGS_ROOT", "lab2")
    monkeypatch.setenv("COVGS_ROBOT", "kinova")
    k = Keys.from_env()
    assert k.joint_state == "lab2/kinova/joint_state"
    assert k.parse_alive(k.alive("perception", "p0")) == ("perception", "p0")
    assert Keys.camera_of(k.image("front")) == "front"


@pytest.mark.parametrize("bad", ["a/b", "*", "x$", ""])
def test_chunks_cannot_inject_wildcards(bad):
    with pytest.raises(ValueError):
        Keys(robot=bad)
