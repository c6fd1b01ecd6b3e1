"""Prescribed-time safety: blow-up windows, barriers, autograd chain, gains and the QP filter."""

from .barriers import (
    Barrier,
    JointBoxBarrier,
    LinearBarrier,
    StackedBarrier,
    TaskSpaceBarrier,
    joint_limit_barrier,
    paper_joint_barrier,
)
from .blowup import WindowSchedule, cap_time, dphi, phi
from .chain import BarrierChain
from .filter import QPResult, SafetyQP
from .gains import GainPolicy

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
