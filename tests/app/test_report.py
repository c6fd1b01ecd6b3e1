"""The sweep report (``python -m ptsf_torch.report``) on sweep folders written by hand in the
layout of a real run (.hydra/overrides.yaml + metrics.json or error.json per job): what counts as
finished, CSV cells a spreadsheet cannot run, windows without a rate."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml

from ptsf_torch.app.report import collect, write_report
from ptsf_torch.app.report import main as report_main


def _controller(rates: list) -> dict:
    """A controller entry of metrics.json (the keys the report reads)."""
    return {
        "ptsf_rate": rates,
        "ptsf_rate_strict": rates,
        "ptsf_rate_certified": rates,
        "min_h": [0.25, -0.5],
        "tracking_rmse": 0.1,
        "qp_infeasible_steps": 0,
    }


def _metrics(rates: list, **extra) -> dict:
    return {
        "controllers": {"nominal": _controller(rates), "ptsgpc": _controller(rates)},
        "gp": {"uniform_coverage": 1.0, "pointwise_coverage": 1.0},
        "timings_s": {"total": 2.5},
        "job": {"overrides": [], "config": {}, "provenance": {}},
        **extra,
    }


def _job(root: Path, name: str, overrides: list[str], *, metrics=None, error=None) -> Path:
    folder = root / name
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if metrics is not None:
        text = metrics if isinstance(metrics, str) else json.dumps(metrics)
        (folder / "metrics.json").write_text(text)
    if error is not None:
        (folder / "error.json").write_text(json.dumps(error))
    return folder


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize(
    "record",
    [
        _metrics([1.0, 1.0]),  # the job record but no marker: a write from before the marker
        _metrics([1.0, 1.0], complete=False),
        _metrics([1.0, 1.0], complete="true"),
        _metrics([1.0, 1.0], complete=1),
        '{"controllers": {"ptsgpc": ',  # not valid JSON
        [1, 2],  # valid JSON, not a record
    ],
    ids=["no_marker", "false", "string", "one", "truncated", "list"],
)
def test_a_metrics_json_without_complete_true_is_incomplete(tmp_path, record, capsys):
    """Before: a metrics.json with the job record but without ``complete`` counted as finished
    (its rates in the table), one that was not valid JSON as missing."""
    _job(tmp_path, "0", ["seed=0"], metrics=_metrics([1.0, 1.0], complete=True))
    _job(tmp_path, "1", ["seed=1"], metrics=record)
    rows = collect(tmp_path)
    assert [(r["job"], r["status"]) for r in rows] == [("0", "finished"), ("1", "incomplete")]
    assert rows[0]["ptsgpc.ptsf_rate_w2"] == 1.0
    assert not any(k.startswith(("ptsgpc.", "gp.", "time_s")) for k in rows[1])
    assert report_main([str(tmp_path), "--no-plots", "--strict"]) == 1
    assert "2 jobs: 1 finished, 0 failed, 0 missing, 1 incomplete" in capsys.readouterr().out


HYPERLINK = '=HYPERLINK("http://x","y")'


def test_report_csv_escapes_formula_cells_and_keeps_numbers(tmp_path):
    """Before: override values went into report.csv as they were, so a spreadsheet opening it
    ran ``=HYPERLINK(...)`` (CSV injection). Text cells starting with = + - @ tab or CR get a
    leading single quote; numbers, negative ones included, stay numbers."""
    ok = _metrics([1.0, 0.5], complete=True)
    cases = [
        ("0", f"output.label={HYPERLINK}", "safety.alpha=-0.5", "tag=-rm"),
        ("1", "output.label=+SUM(1,2)", "safety.alpha=100", "tag=@cmd"),
        ("2", "output.label=\tx", "safety.alpha=-1e3", "tag=plain"),
    ]
    for name, *overrides in cases:
        _job(tmp_path, name, overrides, metrics=ok)
    _job(tmp_path, "3", ["output.label=\rx", "safety.alpha=-2", "tag=-inf"], error=None)
    error = {"error_type": "=1+2", "message": "boom"}
    _job(tmp_path, "4", ["output.label=a", "safety.alpha=1", "tag=b"], error=error)
    _job(tmp_path, "-7", ["output.label=c", "safety.alpha=2", "tag=d"], metrics=ok)
    write_report(tmp_path, plots=False)
    rows = _rows(tmp_path / "report.csv")
    assert [r["job"] for r in rows] == ["0", "1", "2", "3", "4", "-7"]  # a numeric text cell
    labels = [r["output.label"] for r in rows]
    assert labels == [f"'{HYPERLINK}", "'+SUM(1,2)", "'\tx", "'\rx", "a", "c"]
    assert [r["tag"] for r in rows] == ["'-rm", "'@cmd", "plain", "-inf", "b", "d"]
    assert [float(r["safety.alpha"]) for r in rows] == [-0.5, 100, -1000, -2, 1, 2]
    assert [r["safety.alpha"] for r in rows][:2] == ["-0.5", "100"]  # no quote: numeric cells
    assert rows[0]["ptsgpc.min_h"] == "-0.5"
    assert rows[4]["error"] == "'=1+2: boom" and rows[4]["status"] == "failed"
    assert rows[3]["status"] == "missing"
    cells = [c for r in rows for c in r.values()]
    assert not any(c.startswith(("=", "+", "@", "\t", "\r")) for c in cells)
    assert all(c.startswith("-") and float(c) < 0 for c in cells if c.startswith("-"))


def test_windows_without_a_rate_print_as_n_a(tmp_path, capsys):
    """A horizon that ends before the last window leaves its rate null (as a real run of
    ``sim.horizon=0.1`` with windows [0, 1) and [1, 3) does). Before: the console table crashed
    with ``TypeError: unsupported format string passed to NoneType.__format__``."""
    _job(tmp_path, "0", ["sim.horizon=0.1"], metrics=_metrics([0.0, None], complete=True))
    _job(tmp_path, "1", ["sim.horizon=2"], metrics=_metrics([1.0, 0.5], complete=True))
    assert report_main([str(tmp_path), "--strict"]) == 0  # with the plots of the last window
    out = capsys.readouterr().out.splitlines()
    assert out[2].split() == ["0", "finished", "0.1", "0.00/n/a"]
    assert out[3].split() == ["1", "finished", "2", "1.00/0.50"]
    rows = _rows(tmp_path / "report.csv")
    assert rows[0]["ptsgpc.ptsf_rate_w2"] == "" and rows[1]["ptsgpc.ptsf_rate_w2"] == "0.5"
    assert (tmp_path / "report_sim.horizon.png").is_file()


def test_the_default_plot_takes_the_last_reached_window(tmp_path):
    """A sweep whose horizon ends before the last window (the small sweep everyone tries first)
    plots the rate of the last window it reached, not an empty plot, and says which."""
    from ptsf_torch.app.report import _plot_figure, _series

    _job(tmp_path, "0", ["safety.alpha=100"], metrics=_metrics([0.5, None], complete=True))
    _job(tmp_path, "1", ["safety.alpha=400"], metrics=_metrics([1.0, None], complete=True))
    rows = collect(tmp_path)
    for r in rows:
        r["filtered_controllers"] = ["ptsgpc"]
    series = _series(rows, "ptsf_rate_last")
    assert series == {"ptsgpc": [0.5, 1.0]}
    ax = _plot_figure(rows, "safety.alpha", "ptsf_rate_last", series).axes[0]
    assert [list(line.get_ydata()) for line in ax.get_lines()] == [[0.5, 1.0]]
    assert "(w1)" in ax.get_ylabel() and not ax.texts


def test_report_md_has_a_table_per_controller(tmp_path):
    _job(tmp_path, "0", ["safety.alpha=100"], metrics=_metrics([0.5, None], complete=True))
    _job(tmp_path, "1", ["safety.alpha=400"], error={"error_type": "ConfigError", "message": "x"})
    write_report(tmp_path, plots=False)
    md = (tmp_path / "report.md").read_text()
    assert "## Jobs" in md and "## nominal" in md and "## ptsgpc" in md
    assert "| 0 | 100 | 0.50/0.50/0.50 | n/a/n/a/n/a | -0.5 | 0.1 | 0 |" in md
    assert "| 1 | failed | 400 |" in md
    assert max(len(line) for line in md.splitlines()) < 160


@pytest.mark.slow
def test_a_short_real_sweep_gives_a_non_empty_plot(tmp_path):
    """The first sweep a user tries: horizon 0.5 (window 2 not reached), two alphas; the report
    exits 0 and its default plot has every filtered controller's line (~80 s)."""
    import os
    import subprocess
    import sys

    from ptsf_torch.app.report import _plot_figure, _series

    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    args = ["+experiment=two_link", "runs=2", "sim.horizon=0.5", "safety.alpha=100,400"]
    args += ["data.num_points=49", "output.figures=false", "progress=false"]
    cmd = [sys.executable, "-m", "ptsf_torch.train", "-m", *args, f"hydra.sweep.dir={tmp_path}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert report_main([str(tmp_path)]) == 0
    rows = [r for r in collect(tmp_path) if r["status"] == "finished"]
    assert len(rows) == 2
    ax = _plot_figure(rows, "safety.alpha", "ptsf_rate_last", _series(rows, "ptsf_rate_last"))
    assert len(ax.axes[0].get_lines()) == 3 and not ax.axes[0].texts
    assert (tmp_path / "report_safety.alpha.png").is_file()


def test_report_csv_escapes_formula_header_cells(tmp_path):
    """The header row is escaped like the cells: a controller name from metrics.json (and so
    its columns) starting with = or @ is written with a leading single quote."""
    metrics = _metrics([1.0, 0.5], complete=True)
    metrics["controllers"]["=cmd()"] = metrics["controllers"].pop("nominal")
    metrics["controllers"]["@SUM(1)"] = metrics["controllers"].pop("ptsgpc")
    _job(tmp_path, "0", ["seed=0"], metrics=metrics)
    write_report(tmp_path, plots=False)
    with (tmp_path / "report.csv").open(newline="") as fh:
        header = next(csv.reader(fh))
    assert "'=cmd().ptsf_rate_w1" in header and "'@SUM(1).ptsf_rate_w1" in header
    assert not any(c.startswith(("=", "+", "-", "@", "\t", "\r")) for c in header)
