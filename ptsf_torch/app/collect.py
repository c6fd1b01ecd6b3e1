"""``python -m ptsf_torch.collect +experiment=panda_mujoco``: excitation logs from the MuJoCo plant.

The experiment's robot and its MuJoCo plant (``uncertainty.model``: sim.mujoco_plant.
MujocoUncertainty) run ``collect.trajectories`` excitation trajectories, all at once (one batch
of MuJoCo rollouts), and each is written as one ``.npz`` into ``collect.output_dir`` (relative
to the directory the command was started in).

Excitation (per trajectory j and joint i): a multisine around the experiment's reference

    q_e,i(t) = q_d,i(t) + a_i / K sum_k sin(2 pi f_k t + phi_jik),   phi ~ U[0, 2 pi) (seeded)

with ``collect.frequencies`` f_1..f_K [Hz] and ``collect.amplitude`` a_i [rad], clipped into the
URDF joint limits shrunk by ``collect.limit_margin``, tracked by a PD law with the nominal
model's gravity compensation, u = G(q) + K_p (q_e - q) + K_d (dq_e - dq), clipped to the URDF
effort limits (gains ``collect.kp``/``kd``; null: the experiment's ``nominal.kp``/``kd``). The
controller samples at ``collect.dt`` (null: ``sim.dt``) and holds u (zero-order hold); MuJoCo
steps at its own timestep in between. The PD law sees the true state; the logged q, dq carry
Gaussian measurement noise (``collect.noise_std.q`` [rad], ``.dq`` [rad/s]).

File format (one file per trajectory, ``<name>_<j>.npz``): ``t (T,)`` [s] strictly increasing;
``q, dq (T, n)`` [rad, rad/s]; ``u (T, n)`` [N m], u[k] applied on [t[k], t[k+1]); ``segment
(T,)`` the trajectory id j; ``qdd_true (T, n)`` MuJoCo's qacc at the (noise-free) sample under
the applied torque; ``d_true (T, n)`` = qdd_true - (f + g u[k]) of the nominal model (an input
delay included: the applied torque is the delayed one); ``meta``: a 0-d string array with JSON
(robot, joint_names, source ``mujoco <version>``, timestep, rate_hz, effects, excitation, noise).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ptsf_torch.app.compose import _instantiate, apply_threads
from ptsf_torch.app.config import config_dir, plain
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.seeding import seeded

__all__ = ["collect", "excitation", "main"]

log = logging.getLogger("ptsf_torch")


def _vector(name: str, value, m: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    arr = np.full(m, float(arr)) if arr.ndim == 0 else arr
    if arr.shape != (m,) or not np.all(np.isfinite(arr)):
        raise ConfigError(expected(name, f"a number or {m} numbers", value))
    return arr


def excitation(reference, t: np.ndarray, amplitude, frequencies, phases, limits):
    """``(q_e, dq_e)`` each ``(J, T, m)``: the multisine of the module docstring for phases
    ``(J, m, K)``, amplitude ``(m,)`` and ``frequencies (K,)`` [Hz] at times ``t (T,)``, clipped
    into ``limits`` (lower, upper ``(m,)``; dq_e zero where clipped)."""
    tt = torch.as_tensor(t, dtype=torch.float64)
    q_d, dq_d = (reference.derivative(tt, k).double().cpu().numpy() for k in (0, 1))
    w = 2 * math.pi * np.asarray(frequencies, dtype=float)  # (K,)
    arg = w[None, None, None, :] * t[None, :, None, None] + phases[:, None, :, :]  # (J,T,m,K)
    K = len(w)
    q_e = q_d[None] + amplitude / K * np.sin(arg).sum(-1)
    dq_e = dq_d[None] + amplitude / K * (w * np.cos(arg)).sum(-1)
    lo, hi = limits
    clipped = (q_e < lo) | (q_e > hi)
    return np.clip(q_e, lo, hi), np.where(clipped, 0.0, dq_e)


def _plant_of(cfg: DictConfig, kw: dict):
    """The robot and its MuJoCo uncertainty (``uncertainty.model``), or a ConfigError."""
    robot = _instantiate(cfg.robot, "robot", **kw)
    family = _instantiate(cfg.uncertainty.model, "uncertainty.model", **kw)
    if getattr(family, "true_plant", None) is None or getattr(family, "d_along", None) is None:
        raise ConfigError(
            expected(
                "uncertainty.model",
                "a MuJoCo plant (ptsf_torch.sim.mujoco_plant.MujocoUncertainty, e.g. "
                "+experiment=panda_mujoco)",
                OmegaConf.select(cfg, "uncertainty.model._target_"),
            )
        )
    return robot, family


def _gains(cfg: DictConfig, m: int) -> tuple[np.ndarray, np.ndarray]:
    c = cfg.collect
    kp = c.kp if c.kp is not None else OmegaConf.select(cfg, "nominal.kp")
    kd = c.kd if c.kd is not None else OmegaConf.select(cfg, "nominal.kd")
    if kp is None or kd is None:
        raise ConfigError(expected("collect.kp", "PD gains (or nominal.kp/kd)", None))
    return _vector("collect.kp", plain(kp), m), _vector("collect.kd", plain(kd), m)


def _simulate(cfg, robot, family, q_e, dq_e, dt: float):
    """Closed loop of every trajectory at once: states ``x (J, T, 2m)``, inputs ``u (J, T, m)``."""
    m = robot.dof
    kp, kd = (torch.from_numpy(g) for g in _gains(cfg, m))
    effort = robot.effort_limits.detach().cpu().double()
    plant = family.true_plant(dt)
    J, T = q_e.shape[:2]
    x = torch.from_numpy(np.concatenate([q_e[:, 0], dq_e[:, 0]], -1))
    plant.reset(0.0, x)
    xs, us = (
        torch.empty(J, T, 2 * m, dtype=torch.float64),
        torch.empty(J, T, m, dtype=torch.float64),
    )
    qe, dqe = torch.from_numpy(q_e), torch.from_numpy(dq_e)
    for k in range(T):
        q, dq = x[:, :m], x[:, m:]
        gravity = robot.dynamics_terms(q, torch.zeros_like(dq))[2]
        u = gravity + kp * (qe[:, k] - q) + kd * (dqe[:, k] - dq)
        u = torch.maximum(torch.minimum(u, effort), -effort)
        xs[:, k], us[:, k] = x, u
        x = plant.step(x, u, dt)
        if not bool(torch.isfinite(x).all()):
            raise ConfigError(expected("collect", "an excitation MuJoCo can follow", "non-finite"))
    return xs, us


def _meta(cfg, robot, family, dt: float) -> dict:
    desc = family.describe()
    c = plain(cfg.collect)
    return {
        "robot": OmegaConf.select(cfg, "robot.urdf") or type(robot).__name__,
        "experiment": cfg.get("experiment_name"),
        "joint_names": list(robot.joint_names),
        "source": f"mujoco {desc['version']}",
        "timestep": desc["timestep"],
        "integrator": desc["integrator"],
        "rate_hz": 1.0 / dt,
        "effects": desc["effects"],
        "excitation": {k: c[k] for k in ("frequencies", "amplitude", "limit_margin", "duration")},
        "noise_std": c["noise_std"],
        "seed": cfg.seed,
    }


def collect(cfg: DictConfig) -> list[Path]:
    """Run the excitation trajectories of ``cfg.collect`` and write their logs; returns the
    files written (module docstring)."""
    apply_threads(cfg)
    c = cfg.collect
    kw = dict(dtype=torch.float64, device=torch.device("cpu"))
    robot, family = _plant_of(cfg, kw)
    reference = _instantiate(cfg.reference, "reference", **kw)
    m = robot.dof
    dt = float(c.dt if c.dt is not None else cfg.sim.dt)
    if not (c.trajectories >= 1 and c.duration > dt):
        raise ConfigError(expected("collect.duration", f"> collect.dt = {dt}", c.duration))
    T = int(round(c.duration / dt))
    t = dt * np.arange(T)
    gen = seeded(cfg.seed, 11)
    K = len(c.frequencies)
    phases = 2 * math.pi * torch.rand(c.trajectories, m, K, generator=gen, dtype=torch.float64)
    lo, hi = (b.detach().cpu().double().numpy() for b in robot.joint_limits)
    margin = float(c.limit_margin)
    amplitude = _vector("collect.amplitude", plain(c.amplitude), m)
    q_e, dq_e = excitation(
        reference, t, amplitude, plain(c.frequencies), phases.numpy(), (lo + margin, hi - margin)
    )
    x, u = _simulate(cfg, robot, family, q_e, dq_e, dt)
    with torch.no_grad():
        d_true = family.d_along(x, u)
        qdd_true = d_true + robot.dynamics(x, u)[..., m:]
    return _write(cfg, robot, family, t, x, u, qdd_true, d_true, gen, dt)


def _write(cfg, robot, family, t, x, u, qdd_true, d_true, gen, dt) -> list[Path]:
    c, m = cfg.collect, robot.dof
    out_dir = Path(hydra.utils.to_absolute_path(str(c.output_dir)))
    out_dir.mkdir(parents=True, exist_ok=True)
    noise_q, noise_dq = float(c.noise_std.q), float(c.noise_std.dq)
    meta = json.dumps(_meta(cfg, robot, family, dt))
    files = []
    for j in range(x.shape[0]):
        q = x[j, :, :m] + noise_q * torch.randn(len(t), m, generator=gen, dtype=torch.float64)
        dq = x[j, :, m:] + noise_dq * torch.randn(len(t), m, generator=gen, dtype=torch.float64)
        path = out_dir / f"{c.name}_{j:03d}.npz"
        np.savez(
            path,
            t=t,
            q=q.numpy(),
            dq=dq.numpy(),
            u=u[j].numpy(),
            segment=np.full(len(t), j, dtype=np.int64),
            qdd_true=qdd_true[j].numpy(),
            d_true=d_true[j].numpy(),
            meta=np.array(meta),
        )
        files.append(path)
    log.info("collect: %d trajectories x %d samples written to %s", len(files), len(t), out_dir)
    return files


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="collect")
def main(cfg: DictConfig) -> None:
    """``python -m ptsf_torch.collect +experiment=<a MuJoCo experiment>`` (module docstring)."""
    collect(cfg)


if __name__ == "__main__":
    main()
