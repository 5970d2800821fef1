"""Behaviour cloning as the trial runner's per-trial controller, with the real lockstep sim:
``covgs eval trials --method bc --method-arg=--model=M`` (router, sim, the bc process)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from tests.conftest import covgs_cmd


@pytest.mark.slow
def test_one_bc_trial_through_the_real_runner_and_sim(tmp_path):
    from covgs_controller import trials

    assert "bc" in trials.METHODS  # the runner's --method bc is what this test drives
    import torch
    from covgs_baselines.bc import BCConfig, make_net, save_model
    from covgs_baselines.record import record_trajectory

    # a model whose prediction is hammer B's nominal goal posture whatever it sees: the wiring
    # (real images of both cameras in, commands out, CONVERGED to end the trial) is under test
    traj = record_trajectory("B", duration=2.0)
    cfg = BCConfig(width=16, height=12, cameras=["left", "right"], hidden=8, channels=(4, 4, 4, 4))
    net = make_net(cfg, 6, 7)
    with torch.no_grad():
        net.head[-1].weight.zero_()
        net.head[-1].bias.zero_()
    model = save_model(tmp_path / "bc.pt", net.eval(), cfg, traj.end.astype(np.float32), np.ones(7, np.float32),
                       traj.joint_names, ["left", "right"], {"note": "constant"})
    out = tmp_path / "trials.json"
    run = subprocess.run(
        covgs_cmd("eval", "trials", "--method", "bc", f"--method-arg=--model={model}", "--hammers", "B",
                  "--trials", "1", "--seed", "7", "--json", str(out), "--log-dir", str(tmp_path / "logs"),
                  "--sim-arg=--width=160", "--sim-arg=--height=120"),
        capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout + run.stderr
    data = json.loads(out.read_text())
    (res,) = data["results"]
    assert res["hammer"] == "B" and res["trials"] == 1
    (d,) = res["details"]
    assert d["phase"] == "CONVERGED" and 5 <= d["steps"] <= 60, d
    # every frame but possibly the first is answered by the bc process itself: the first frame
    # after the reset can be in flight before the process has it (seen once in CI-like runs; the
    # runner's kick then steps the sim); more would mean the process stopped answering frames
    assert d.get("kicks", 0) <= 1, d
    log = (tmp_path / "logs" / "controller.log").read_text()
    assert "baseline bc --instance" in log and "Traceback" not in log
