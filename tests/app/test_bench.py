"""Smoke test of the benchmark command in its seconds-long mode (no timing is asserted)."""

import json

from hydra import compose, initialize_config_dir

from ptsf_torch.app.bench import run_bench
from ptsf_torch.app.config import config_dir


def test_bench_quick_mode_writes_results(tmp_path, capsys):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(
            config_name="bench", overrides=["bench.quick=true", "bench.full_experiment=false"]
        )
    res = run_bench(cfg, tmp_path)
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert (tmp_path / "bench.md").is_file()
    assert saved["latency"]["steps"] == 30 and saved["latency"]["median_ms"] > 0
    assert [r["runs"] for r in saved["throughput"]] == [1, 4]
    assert saved["baseline"]["step_ms"] > 0 and saved["speedup"]["control_step"] > 0
    assert {r["structure"] for r in saved["gp_training"]} <= {"kronecker", "dense"}
    assert res["targets"] and all("met" in r for r in res["targets"])
    # quick mode: said first and last, no verdicts; the items are numbered in the order they run
    out = capsys.readouterr().out
    assert out.count("quick mode (bench.quick=true)") == 2
    assert all(r["met"] is None for r in saved["targets"])
    assert "| yes |" not in out and "| no |" not in out
    steps = [line.split(" ", 1)[0] for line in out.splitlines() if line[:1].isdigit()]
    steps = [s for s in steps if "/" in s]
    total = len(steps)
    assert total >= 5 and steps == [f"{i}/{total}" for i in range(1, total + 1)]


def test_bench_streaming_item_alone(tmp_path):
    """Item 7 (streaming memory) alone, on two tiny child studies: one batch, then batches."""
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(
            config_name="bench",
            overrides=[
                "bench.streaming.only=true",
                "bench.streaming.horizon=0.02",
                "bench.streaming.studies=[[3,null],[6,3]]",
            ],
        )
    cfg.bench.experiment_overrides += [
        "data.num_points=100",
        "bound.test_points=20",
        "bound.check_resolution=21",
    ]
    res = run_bench(cfg, tmp_path)
    saved = json.loads((tmp_path / "bench.json").read_text())["streaming"]
    assert [(r["runs"], r["batch_size"]) for r in saved["studies"]] == [(3, None), (6, 3)]
    assert all("error" not in r and r["peak_rss_gib"] > 0 for r in saved["studies"])
    assert saved["peak_ratio"] == res["streaming"]["peak_ratio"] > 0
    assert "peak / first" in (tmp_path / "bench.md").read_text()
