"""Prescribed-time safety: blow-up windows, barriers, autograd chain, gains and the QP filter."""

from ptsf_torch.safety.barriers import (
    Barrier,
    JointBoxBarrier,
    LinearBarrier,
    StackedBarrier,
    TaskSpaceBarrier,
    joint_limit_barrier,
    paper_joint_barrier,
)
from ptsf_torch.safety.blowup import WindowSchedule, cap_time, dphi, phi
from ptsf_torch.safety.chain import BarrierChain
from ptsf_torch.safety.filter import QPResult, SafetyQP
from ptsf_torch.safety.gains import GainPolicy

__all__ = [
    "Barrier",
    "JointBoxBarrier",
    "LinearBarrier",
    "TaskSpaceBarrier",
    "StackedBarrier",
    "joint_limit_barrier",
    "paper_joint_barrier",
    "WindowSchedule",
    "cap_time",
    "dphi",
    "phi",
    "BarrierChain",
    "QPResult",
    "SafetyQP",
    "GainPolicy",
]
