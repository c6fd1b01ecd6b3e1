"""The guide (experiments/your_robot.py) runs as written, smoke-sized; the friction points a new
user hit are errors that say what to do. (The README's and docs' code blocks: tests/test_docs.py.)"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def test_guide_runs_as_written_smoke_sized():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "your_robot.py"), "2", "0.3"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("ptsc", "ptsgpc"):
        assert re.search(rf"^{name} strict PTSf rate per window: \[", proc.stdout, re.M), name


def test_guide_defines_its_parts_in_under_65_lines():
    lines = (ROOT / "experiments" / "your_robot.py").read_text().splitlines()
    main = next(i for i, line in enumerate(lines) if line.startswith('if __name__ == "__main__"'))
    assert main < 65  # robot (URDF), barrier, disturbance and nominal law before the run itself


def test_a_full_state_passed_to_a_barrier_names_the_fix():
    from ptsf_torch.core.exceptions import ShapeError
    from ptsf_torch.safety import paper_joint_barrier

    with pytest.raises(ShapeError, match=r"x\[\.\.\., :2\]"):
        paper_joint_barrier()(torch.zeros(3, 5, 4, dtype=torch.float64))
