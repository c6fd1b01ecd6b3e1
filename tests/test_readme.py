"""The README's plain-Python example and the guide (experiments/your_robot.py) run as written,
smoke-sized; the friction points a new user hit are errors that say what to do."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    block = next(b for b in blocks if "SafetyFilterController(robot" in b)
    assert "R, T, dt, g = 10, 3.0, 1e-3" in block  # the sizes the smoke run shrinks
    return block.replace("R, T, dt, g = 10, 3.0, 1e-3", "R, T, dt, g = 2, 0.3, 1e-3")


def test_readme_python_example_runs_and_prints_the_rates(capsys):
    threads = torch.get_num_threads()
    try:
        exec(compile(_readme_example(), "README.md", "exec"), {"__name__": "readme"})
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    assert re.search(r"PTSf rate per window, tolerant: \[[0-9.]+, (None|[0-9.]+)\] strict:", out), (
        out
    )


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


def test_readme_build_example_runs_and_prints_the_rates(capsys, tmp_path, monkeypatch):
    """The one-call example of README "Architecture" (ptsf_torch.build + Study.run), as written
    but with 2 runs, a 0.3 s horizon and its output folder in tmp_path."""
    text = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "build(cfg)" in b)
    assert '"runs=10"' in block and '"outputs/python_two_link"' in block
    block = block.replace('"runs=10"', '"runs=2", "sim.horizon=0.3", "progress=false"')
    block = block.replace('"outputs/python_two_link"', repr(str(tmp_path / "run")))
    threads = torch.get_num_threads()
    try:
        exec(compile(block, "README.md", "exec"), {"__name__": "readme"})
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    assert re.search(r"'ptsgpc': \{'tolerant': \[[0-9.]+, (None|[0-9.]+)\], 'strict'", out), out
    assert (tmp_path / "run" / "metrics.json").is_file()
