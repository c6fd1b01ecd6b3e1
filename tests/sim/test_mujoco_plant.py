"""MuJoCo as the true plant (sim.mujoco_plant): conventions matched to the Pinocchio model of the
same URDF, effects acting as they physically should, the ZOH stepper against the library's RK4
plant, d_true's formula, the collect command's logs and the missing-extra error."""

from __future__ import annotations

import builtins
import json

import numpy as np
import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError

PANDA = dict(
    urdf="pybullet_data:franka_panda/panda.urdf",
    tip_link="panda_grasptarget",
    locked_joints={"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02},
)
IIWA = dict(urdf="pybullet_data:kuka_iiwa/model.urdf")


def _robot(kw):
    pytest.importorskip("mujoco")
    pytest.importorskip("pinocchio")
    pytest.importorskip("pybullet_data")
    from ptsf_torch.dynamics.robots import urdf_robot

    return urdf_robot(backend="pinocchio", gravity=[0.0, 0.0, -9.81], **kw)


@pytest.fixture(scope="module")
def iiwa():
    return _robot(IIWA)


@pytest.fixture(scope="module")
def panda():
    return _robot(PANDA)


def _states(B: int = 16, seed: int = 0):
    g = np.random.default_rng(seed)
    return g.uniform(-1.5, 1.5, (B, 7)), g.uniform(-2.0, 2.0, (B, 7)), g.uniform(-20, 20, (B, 7))


def _arm(robot, **effects):
    from ptsf_torch.sim.mujoco_plant import MujocoArm

    return MujocoArm(robot, effects)


@pytest.mark.parametrize("name", ["iiwa", "panda"])
def test_no_effects_matches_pinocchio(name, request):
    """M to 1e-12, C dq + G to 1e-11 and the forward dynamics to an inverse-dynamics residual of
    1e-10 N m (measured: 5e-15, 4e-14, ~1e-13). Without the panda's mass-0 inertia fix M's
    diagonal is 0.2 off, and without neutralising the URDF damping the iiwa's qacc is."""
    robot = request.getfixturevalue(name)
    arm = _arm(robot)
    q, dq, tau = _states()
    M, bias = arm.terms(q, dq)
    Mp, Cp, Gp = (t.numpy() for t in robot.dynamics_terms(torch.tensor(q), torch.tensor(dq)))
    np.testing.assert_allclose(M, Mp, rtol=0, atol=1e-12)
    np.testing.assert_allclose(bias, Cp + Gp, rtol=0, atol=1e-11)
    qdd = arm.qacc(q, dq, tau)
    residual = np.einsum("bij,bj->bi", Mp, qdd) + Cp + Gp - tau
    assert np.abs(residual).max() < 1e-10


def test_effects_act_as_they_should(iiwa):
    """damping: qacc changes by -M^-1 b dq; armature: M + diag(armature); payload: G equal to
    Pinocchio's of the URDF with the payload link, and different from the nominal G."""
    from ptsf_torch.dynamics.robots.pinocchio_arm import PinocchioArm
    from ptsf_torch.sim.mujoco_plant import Effects, mujoco_xml

    q, dq, tau = _states(8, seed=1)
    base = _arm(iiwa)
    M, _ = base.terms(q, dq)
    b = np.array([0.5, 0.4, 0.3, 0.2, 0.01, 0.01, 0.001])
    change = _arm(iiwa, damping=b.tolist()).qacc(q, dq, tau) - base.qacc(q, dq, tau)
    expect = -np.linalg.solve(M, (b * dq)[..., None])[..., 0]
    np.testing.assert_allclose(change, expect, rtol=1e-7, atol=1e-8)

    a = np.array([0.1, 0.2, 0.05, 0.05, 0.001, 0.002, 0.0001])
    Ma, _ = _arm(iiwa, armature=a.tolist()).terms(q, dq)
    np.testing.assert_allclose(Ma - M, np.broadcast_to(np.diag(a), M.shape), atol=1e-12)

    effects = dict(payload_mass=1.5, payload_com=[0.01, -0.02, 0.05])
    loaded = _arm(iiwa, **effects)
    zero = np.zeros_like(dq)
    _, G_mj = loaded.terms(q, zero)
    xml = mujoco_xml(iiwa.urdf_xml, Effects(**effects).checked(7), "lbr_iiwa_link_7")
    G_pin = PinocchioArm(xml).dynamics_terms(torch.tensor(q), torch.tensor(zero))[2].numpy()
    np.testing.assert_allclose(G_mj, G_pin, rtol=0, atol=1e-11)
    G_nom = iiwa.dynamics_terms(torch.tensor(q), torch.tensor(zero))[2].numpy()
    assert np.abs(G_mj - G_nom).max() > 1.0  # 1.5 kg at the flange: N m on the shoulder
    # independently: the payload's G is d/dq of m g z_p(q), z_p the height of the point
    # payload_com in the flange frame (nominal kinematics, central differences)
    height = _point_height(iiwa, "lbr_iiwa_link_7", np.array(effects["payload_com"]))
    eps, grad = 1e-6, np.empty_like(q)
    for i in range(7):
        step = np.zeros(7)
        step[i] = eps
        grad[:, i] = [(height(qb + step) - height(qb - step)) / (2 * eps) for qb in q]
    np.testing.assert_allclose(G_mj - G_nom, 1.5 * 9.81 * grad, rtol=0, atol=1e-6)


def _point_height(robot, link: str, offset: np.ndarray):
    """q -> world z of ``offset`` in ``link``'s frame (the robot's own Pinocchio model)."""
    import pinocchio as pin

    model, data = robot.engine.model, robot.engine.data
    frame = model.getFrameId(link)

    def height(qb: np.ndarray) -> float:
        pin.framesForwardKinematics(model, data, qb)
        placement = data.oMf[frame]
        return float((placement.translation + placement.rotation @ offset)[2])

    return height


def test_d_true_formula(panda):
    """d_true(x, u) = qacc_MuJoCo(x, u) - (f(x) + g(x) u); ~0 without effects (1e-9 rad/s^2);
    d(x) is d_true at u = C + G; the damping d is -M^-1 b dq at every u."""
    from ptsf_torch.sim.mujoco_plant import MujocoUncertainty

    q, dq, tau = _states(8, seed=2)
    x = torch.tensor(np.concatenate([q, dq], -1))
    u = torch.tensor(tau)
    plain = MujocoUncertainty(panda)
    assert plain.d_true(x, u).abs().max() < 1e-9
    b = [1.0, 1.0, 0.5, 0.5, 0.2, 0.2, 0.1]
    damped = MujocoUncertainty(panda, effects=dict(damping=b))
    f, g = panda.f_and_g(x)
    qdd = torch.tensor(damped.arm.qacc(q, dq, tau))
    expect = qdd - f - (g @ u.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(damped.d_true(x, u), expect, rtol=0, atol=1e-10)
    M = panda.dynamics_terms(x[:, :7], x[:, 7:])[0]
    viscous = -torch.linalg.solve(M, (torch.tensor(b) * x[:, 7:]).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(damped(x), viscous, rtol=1e-7, atol=1e-8)
    spread = damped.misspecification(x.unsqueeze(0), u.unsqueeze(0))["along"]
    assert spread["max"] < 1e-9  # damping alone: d does not depend on u
    armature = MujocoUncertainty(panda, effects=dict(armature=0.1))
    assert armature(x).abs().max() < 1e-9  # u = C + G: no acceleration, with or without it
    report = armature.misspecification(x.unsqueeze(0), u.unsqueeze(0))
    assert report["along"]["median"] > 1.0  # but d(x, u) = ((M + A)^-1 - M^-1)(u - C - G)


def _pd_rollout(robot, plant, dt: float, steps: int):
    from ptsf_torch.control.controllers import NominalController
    from ptsf_torch.sim.rollout import rollout

    q0 = torch.tensor([[0.0, 0.9, 0.0, -1.5, 0.0, 0.9, 0.0], [0.3, 0.6, -0.2, -1.2, 0.2, 1.1, 0.3]])
    x0 = torch.cat([q0, torch.zeros_like(q0)], -1).double()
    target = q0 + 0.2
    kp = torch.tensor([600.0, 1000.0, 150.0, 400.0, 10.0, 8.0, 1.0]).double()
    kd = torch.tensor([50.0, 80.0, 12.0, 22.0, 0.6, 0.5, 0.05]).double()

    def law(t, x):
        G = robot.dynamics_terms(x[:, :7], torch.zeros_like(x[:, 7:]))[2]
        return G + kp * (target - x[:, :7]) - kd * x[:, 7:]

    return rollout(plant, NominalController(law), x0, steps * dt, dt)


def test_closed_loop_matches_library_rk4(iiwa):
    """50 control steps of a PD law (dt = 4 ms, ZOH), d = 0. MuJoCo's RK4 at 0.5 ms against the
    library's RK4 plant: (a) the library at 4 ms, closed loop: q to 1e-7, dq to 1e-5 (measured
    4.8e-8 and 3.2e-6: the library's own RK4 error at 4 ms, O(dt^5) per step, on the stiff
    wrist); (b) each hold interval re-integrated by the library in 8 RK4 steps of 0.5 ms from
    MuJoCo's x_k under u_k (sim.rollout.between_samples): MuJoCo's x_k+1 and its recorded
    substep states to 1e-12 (measured 8e-15: the same scheme)."""
    from ptsf_torch.dynamics.systems import Plant
    from ptsf_torch.sim.mujoco_plant import MujocoUncertainty
    from ptsf_torch.sim.rollout import between_samples

    dt, steps = 0.004, 50
    mj = MujocoUncertainty(iiwa)
    ro_mj = _pd_rollout(iiwa, mj.true_plant(dt), dt, steps)
    ro_lib = _pd_rollout(iiwa, Plant(iiwa, None), dt, steps)
    diff = (ro_mj.x - ro_lib.x).abs()
    assert diff[..., :7].max() < 1e-7 and diff[..., 7:].max() < 1e-5
    assert (ro_mj.x[:, -1] - ro_mj.x[:, 0]).abs().max() > 0.05  # the arm did move
    fine = ro_mj.derived["x_fine"]
    assert fine.shape == (2, steps, 7, 14)
    mid, end_error = between_samples(Plant(iiwa, None), ro_mj.x, ro_mj.u, dt, 8)
    assert end_error.max() < 1e-12
    assert (mid - fine).abs().max() < 1e-12


def test_input_delay_applies_the_earlier_command(iiwa):
    """delay = 1: the torque on [t_k, t_k+1) is u_{k-1} (u_0 on the first period)."""
    from ptsf_torch.sim.mujoco_plant import MujocoUncertainty

    x = torch.tensor(np.concatenate(_states(2, seed=3)[:2], -1))
    u0, u1 = (torch.tensor(_states(2, seed=s)[2]) for s in (4, 5))
    delayed = MujocoUncertainty(iiwa, effects=dict(delay=1)).true_plant(0.004)
    prompt = MujocoUncertainty(iiwa).true_plant(0.004)
    delayed.reset(0.0, x)
    got = delayed.step(delayed.step(x, u0, 0.004), u1, 0.004)
    want = prompt.step(prompt.step(x, u0, 0.004), u0, 0.004)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert (prompt.step(prompt.step(x, u0, 0.004), u1, 0.004) - want).abs().max() > 1e-6


def test_collect_writes_valid_logs(tmp_path, iiwa):
    """The collect command's npz files: shapes, strictly increasing t, torques within the URDF
    effort limits, positions within the joint limits, meta JSON, qdd_true - d_true = f + g u."""
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.collect import collect
    from ptsf_torch.app.config import config_dir

    out = tmp_path / "logs"
    overrides = [
        "+experiment=iiwa7_mujoco",
        "collect.trajectories=2",
        "collect.duration=0.2",
        f"collect.output_dir={out}",
        "collect.noise_std.q=0.0",
        "collect.noise_std.dq=0.0",
    ]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="collect", overrides=overrides)
    files = collect(cfg)
    assert [f.name for f in files] == ["traj_000.npz", "traj_001.npz"]
    effort = iiwa.effort_limits.numpy()
    lo, hi = (b.numpy() for b in iiwa.joint_limits)
    for j, path in enumerate(files):
        z = np.load(path)
        T = z["t"].shape[0]
        assert T == 50
        for key in ("q", "dq", "u", "qdd_true", "d_true"):
            assert z[key].shape == (T, 7) and np.isfinite(z[key]).all()
        assert np.all(np.diff(z["t"]) > 0)
        assert (z["segment"] == j).all()
        assert np.all(np.abs(z["u"]) <= effort + 1e-12)
        assert np.all((z["q"] >= lo) & (z["q"] <= hi))
        meta = json.loads(str(z["meta"]))
        assert meta["joint_names"] == iiwa.joint_names
        assert meta["source"].startswith("mujoco ") and meta["rate_hz"] == pytest.approx(250.0)
        assert meta["effects"]["payload_mass"] == 1.0
        x = torch.tensor(np.concatenate([z["q"], z["dq"]], -1))
        nominal = iiwa.dynamics(x, torch.tensor(z["u"]))[:, 7:].numpy()
        np.testing.assert_allclose(z["qdd_true"] - z["d_true"], nominal, rtol=1e-9, atol=1e-7)


def test_missing_extra_names_it(monkeypatch):
    """Without mujoco, building the plant raises a ConfigError naming the [mujoco] extra."""
    real_import = builtins.__import__

    def no_mujoco(name, *args, **kwargs):
        if name == "mujoco" or name.startswith("mujoco."):
            raise ImportError("No module named 'mujoco'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_mujoco)
    from ptsf_torch.sim.mujoco_plant import import_mujoco

    with pytest.raises(ConfigError, match=r"\[mujoco\]"):
        import_mujoco()


def test_offsets_and_sampling_period_are_checked(iiwa):
    from ptsf_torch.sim.mujoco_plant import MujocoUncertainty

    mj = MujocoUncertainty(iiwa)
    with pytest.raises(ConfigError, match="offset_width"):
        mj.with_offset(torch.ones(3, 7))
    with pytest.raises(ConfigError, match="sim.dt"):
        mj.true_plant(0.0007)


def test_states_equal_in_every_run_are_evaluated_once(iiwa, monkeypatch):
    """d of states ``(R, Q, 2m)`` that are the same in every run (the uniform check's points)
    equals d of each run's states, from one mj_forward per state instead of R."""
    from ptsf_torch.sim.mujoco_plant import MujocoUncertainty

    d = MujocoUncertainty(iiwa, effects=dict(payload_mass=1.0, armature=0.01))
    gen = torch.Generator().manual_seed(0)
    x = 0.5 * torch.randn(1, 4, 14, generator=gen, dtype=torch.float64)
    want = torch.cat([d(x[:, k : k + 1]) for k in range(4)], 1)  # one state at a time
    calls = []
    real = d.arm.qacc
    monkeypatch.setattr(d.arm, "qacc", lambda q, dq, tau: calls.append(len(q)) or real(q, dq, tau))
    got = d(x.expand(3, -1, -1))
    assert got.shape == (3, 4, 7) and calls == [4]
    torch.testing.assert_close(got, want.expand(3, -1, -1), rtol=1e-12, atol=1e-12)
    other = x.expand(3, -1, -1).clone()
    other[1] += 0.1  # runs that differ: every state evaluated
    d(other)
    assert calls[-1] == 12
