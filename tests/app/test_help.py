"""``python -m ptsf_torch.train --help`` (conf/hydra/help/ptsf.yaml): the main keys, each one a
real key of the composed config."""

from __future__ import annotations

import subprocess
import sys


def _help() -> str:
    proc = subprocess.run(
        [sys.executable, "-m", "ptsf_torch.train", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_help_lists_main_keys_that_exist(compose_cfg):
    text = _help()
    assert "Usage: python -m ptsf_torch.train" in text
    assert "nominal: cascaded_pd, linear_feedback" in text  # the config groups
    lines = text.split("== Main keys ==\n", 1)[1].split("\n\n", 1)[0].splitlines()
    keys = [k for line in lines if not line.startswith(" ") for k in line[:17].split(", ")]
    keys = [k.strip() for k in keys if k.strip()]
    cfg = compose_cfg(["+experiment=two_link_finetune"])  # the one config with every section
    assert len(keys) >= 20
    missing = [k for k in keys if k != "experiment" and k not in cfg]
    assert not missing, missing
    assert {"runs", "safety", "qp", "bound", "nominal"} <= set(keys)
