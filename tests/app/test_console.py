"""What a run prints: a log without terminal control codes when the output is a file, a line
for every long phase, and an error printed once, without Hydra's footer (subprocesses)."""

from __future__ import annotations

import os
import subprocess
import sys

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
ENV.pop("HYDRA_FULL_ERROR", None)
SMALL = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=0.3",
    "data.num_points=49",
    "output.figures=false",
]


def _train(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    """``python -m ptsf_torch.train ...`` with stdout and stderr into one pipe (not a terminal),
    its output as it was written."""
    cmd = [sys.executable, "-m", "ptsf_torch.train", *args]
    proc = subprocess.run(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=ENV, timeout=timeout
    )
    proc.stdout = proc.stdout.decode()  # (bytes: text mode would turn "\r" into "\n")
    return proc


def test_a_log_file_has_no_bars_and_a_line_per_phase(tmp_path):
    """Progress on (the default), output to a pipe: no cursor control, no carriage-return
    redraws; the GP fit, the bound check, every controller's simulation, the between-samples
    re-check and rollouts.npz each have a line."""
    proc = _train(*SMALL, f"hydra.run.dir={tmp_path}")
    assert proc.returncode == 0, proc.stdout[-3000:]
    log = proc.stdout
    assert "\x1b[" not in log and "\r" not in log, log[:2000]
    for line in (
        "GP: data and fit ...",
        "GP: error bound checked",
        "ptsgpc: simulating 2 runs x 300 steps ...",
        "ptsc: simulating",
        "nominal: simulating",
        "ptsgpc: rates re-checked between samples",
        "rollouts.npz: writing: done in",
        "summary",
    ):
        assert line in log, (line, log)
    assert max(len(line) for line in log.splitlines()) < 140


def test_an_error_is_printed_once_without_hydras_footer(tmp_path):
    proc = _train("+experiment=two_link", "sim.dt=-1", f"hydra.run.dir={tmp_path}")
    assert proc.returncode == 1
    out = proc.stdout
    assert out.count("sim.dt: expected a finite number > 0 (got -1)") == 1, out
    assert "HYDRA_FULL_ERROR" not in out and "Error executing job" not in out, out
    assert "Traceback" not in out, out
    assert (tmp_path / "error.json").is_file()
