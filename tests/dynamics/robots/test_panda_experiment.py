"""+experiment=panda through the Hydra pipeline, CI-sized: Pinocchio dynamics with the fingers
locked, URDF torque limits in the QP, the payload + friction d (robots/payload.py) and its 14-D
GP input. The 100-run study itself is in the README (python -m ptsf_torch.train
+experiment=panda)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("pinocchio")
pytest.importorskip("pybullet_data")

from ptsf_torch.app.bench_robots import study_report  # noqa: E402
from ptsf_torch.app.compose import build_setup
from ptsf_torch.app.train import run  # noqa: E402

SMALL = [
    "+experiment=panda",
    "runs=2",
    "sim.horizon=0.02",
    "data.num_points=30",
    "gp.optimize=false",
    "bound.test_points=20",
    "bound.check_points=256",
    "output.figures=false",
    "progress=false",
]


def test_panda_setup(compose_cfg):
    setup, specs = build_setup(compose_cfg(SMALL))
    robot = setup.system
    assert type(robot).__name__ == "PinocchioArm" and robot.dof == 7
    assert setup.qp_kwargs["u_max"] == [87.0] * 4 + [12.0] * 3
    assert setup.qp_kwargs["u_min"] == [-87.0] * 4 + [-12.0] * 3
    assert setup.barrier.dim == 14 + 2 + 1 and setup.input_map.dim == 14
    # the payload's gravity torque: RNEA of the payload alone equals a finite difference of its
    # potential energy m_p g z_payload(q) (here at the grasp target + 5 cm along its z axis)
    d = setup.d_true.nominal()
    q = torch.tensor([[0.1, 0.3, 0.0, -2.0, 0.0, 2.3, 0.8]], dtype=torch.float64)
    tau = d.torques(q.numpy(), np.zeros((1, 7)))  # no friction at dq = 0
    assert np.abs(tau).max() > 1.0
    M = robot.mass_matrix(q)
    x = torch.cat([q, torch.zeros_like(q)], -1)
    expected = torch.linalg.solve(M, torch.from_numpy(tau).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(d(x), expected, rtol=1e-10, atol=1e-12)


def test_panda_short_run_reports_torque_limits(compose_cfg, tmp_path):
    m = run(compose_cfg(SMALL), tmp_path)
    assert set(m["controllers"]) == {"nominal", "ptsc", "ptsgpc", "oracle"}
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["complete"]
    # study_report reads the run folder's Hydra record; here run() wrote no .hydra/: add it
    (tmp_path / ".hydra").mkdir()
    from omegaconf import OmegaConf

    OmegaConf.save(compose_cfg(SMALL), tmp_path / ".hydra" / "config.yaml")
    rep = study_report(tmp_path)
    assert rep["u_max"] == [87.0] * 4 + [12.0] * 3
    # the fractions of (run, step) pairs with some torque on its URDF limit, recomputed from the
    # saved inputs (a joint is on its limit within 1e-6 max(1, |limit|), sim.metrics); the
    # values measured on this 2-run, 10-step case: ptsgpc saturates at every step, ptsc and the
    # oracle at 4 of 20 (joint 6 of one run)
    bounds = np.array([87.0] * 4 + [12.0] * 3)
    arrays = np.load(tmp_path / "rollouts.npz")
    measured = {"ptsc": 0.2, "ptsgpc": 1.0, "oracle": 0.2}
    for name in ("ptsc", "ptsgpc", "oracle"):
        u = arrays[f"{name}/u"]  # (R, T, 7)
        on_limit = np.abs(u) >= bounds - 1e-6 * bounds
        frac = rep[name]["torque_limit_active_fraction"]
        assert frac == float(on_limit.any(-1).mean()) == measured[name]
        per_joint = rep[name]["torque_limit_active_fraction_per_joint"]
        np.testing.assert_allclose(per_joint, on_limit.mean((0, 1)), rtol=1e-15, atol=0)
        assert rep[name]["torque_limit_active_runs"] == int(on_limit.any((1, 2)).sum())
    # the box is a hard constraint of the QP (only barrier rows get slack)
    u = arrays["ptsc/u"]
    assert np.isfinite(u).all() and (np.abs(u) <= bounds * (1 + 1e-9)).all()
