"""Your own robot, barrier, disturbance and nominal law: PTSC vs PTSGPC (README "Guide").
Run: python experiments/your_robot.py [runs] [horizon]   (CI runs it with 2 runs, 0.3 s)."""

import sys
import tempfile
from pathlib import Path

import torch

import ptsf_torch
from ptsf_torch.safety import Barrier

LINK = """<link name="l{i}"><inertial><origin xyz="{c} 0 0"/><mass value="{m}"/><inertia ixx="0"
 ixy="0" ixz="0" iyy="{I}" iyz="0" izz="{I}"/></inertial></link><joint name="j{i}" type="revolute">
 <parent link="{p}"/><child link="l{i}"/><origin xyz="{o} 0 0"/><axis xyz="0 0 1"/>
 <limit lower="-9" upper="9" effort="300" velocity="9"/></joint>"""


def write_urdf(path: Path, lengths=(0.8, 0.6), masses=(2.0, 1.0)) -> Path:
    """1. The robot: a planar arm of uniform rods (any URDF file works the same way)."""
    links, parent, origin = [], "base", 0.0
    for i, (length, mass) in enumerate(zip(lengths, masses)):
        I = mass * length**2 / 12
        links.append(LINK.format(i=i, c=length / 2, m=mass, I=I, p=parent, o=origin))
        parent, origin = f"l{i}", length
    path.write_text(f'<robot name="mine"><link name="base"/>{"".join(links)}</robot>')
    return path


class DiscBarrier(Barrier):
    """2. The barrier: stay in a disc of joint space, h(q) = r^2 - |q - centre|^2 >= 0."""

    def __init__(self, centre, radius, robot=None, dtype=torch.float64, device="cpu"):
        super().__init__(2, ["disc"], robot)
        self.centre, self.r2 = torch.tensor(centre, dtype=dtype, device=device), radius**2

    def __call__(self, q):
        return (self.r2 - (q - self.centre).pow(2).sum(-1)).unsqueeze(-1)


class Payload:
    """3. The unknown torque d(x): an unmodelled payload (gravity-like) plus a per-run offset."""

    def __init__(self, weight, offset=None, dtype=torch.float64, device="cpu"):
        self.m, self.weight, self.offset = 2, weight, offset

    def with_offset(self, offset):  # one member per Monte Carlo run: offset (R, 2)
        return Payload(self.weight, offset)

    def __call__(self, x):  # x (R, ..., 4) -> d (R, ..., 2)
        q1, q12 = x[..., 0], x[..., 0] + x[..., 1]
        d = self.weight * torch.stack([2 * torch.cos(q1) + torch.cos(q12), torch.cos(q12)], -1)
        return d if self.offset is None else d + self.offset.view(-1, *[1] * (x.dim() - 2), 2)


def damped_pd(reference, *, order, kp, kd, dtype=torch.float64, device="cpu"):
    """4. The nominal law u_nom(t, x) = kp (q_d - q) - kd dq (no velocity feedforward)."""
    return lambda t, x: kp * (reference(t, 1).to(x) - x[..., :2]) - kd * x[..., 2:]


if __name__ == "__main__":  # 5. compose the paper's study with the four parts and run it
    runs, horizon = (sys.argv[1:] + ["20", "3.0"])[:2]
    out = Path(tempfile.mkdtemp(prefix="your_robot_"))
    cfg = ptsf_torch.compose_config(
        ["+experiment=two_link", f"runs={runs}", f"sim.horizon={horizon}", "progress=false",
         "output.figures=false", "reference.amplitude=[1.0,1.0]", "reference.offset=[1.5,0.0]"]
    )  # fmt: skip
    cfg.robot = {"_target_": "ptsf_torch.dynamics.robots.urdf_robot", "urdf": str(write_urdf(out / "a.urdf")),
                 "gravity": [0.0, -9.81, 0.0]}  # fmt: skip
    cfg.barrier = {"_target_": "__main__.DiscBarrier", "centre": [1.5, 0.0], "radius": 0.8}
    cfg.uncertainty = {
        "model": {"_target_": "__main__.Payload", "weight": 8.0},
        "offset_width": 3.0,
    }
    cfg.nominal = {"_target_": "__main__.damped_pd", "kp": 50.0, "kd": 25.0}
    results = ptsf_torch.build(cfg).run(out)  # GP, nominal / PTSC / PTSGPC / oracle, metrics
    for name in ("ptsc", "ptsgpc"):
        print(name, "strict PTSf rate per window:", results.rates(name)["strict"])
