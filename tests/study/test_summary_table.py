"""study.experiment.summary_table: cut and unreached windows read as such, short lines."""

from __future__ import annotations

from ptsf_torch.study.experiment import summary_table


def _controller(rates):
    return {
        "ptsf_rate": rates,
        "ptsf_rate_strict": rates,
        "ptsf_rate_certified": rates,
        "min_h": [-0.02, None],
        "tracking_rmse": 1.4,
        "qp_infeasible_steps": 0,
        "max_abs_u": 130.0,
        "between_samples": {"substeps": 10, "ptsf_rate_strict": rates},
    }


def _metrics(horizon: float, rates) -> dict:
    windows = [[0.0, 1.0], [1.0, 3.0]]
    described = []
    for t0, T in windows:
        text = f"[{t0:g}, {t0 + T:g})"
        if t0 + T > horizon:
            text += f" (cut by the horizon at t = {horizon:g})"
        described.append(text)
    return {
        "controllers": {"ptsc": _controller(rates), "ptsgpc": _controller(rates)},
        "windows": windows,
        "windows_described": described,
        "gp": {
            "prior_mean": {"kind": "constant"},
            "bound": {"kind": "lederer"},
            "test_rmse": [3.42, 3.48],
            "required_coverage": 0.98,
            "uniform_coverage": 1.0,
            "uniform_coverage_ok": True,
            "worst_ratio": {"value": 0.758, "run": 0, "output": 1, "input": [3.14159, -1.46608]},
            "pointwise_coverage": 1.0,
        },
    }


def test_a_cut_window_is_named_by_its_simulated_part_and_starred():
    text = summary_table(_metrics(0.3, [0.0, None]))
    head = text.splitlines()[0]
    assert "w1 [0, 0.3) of [0, 1)" in head and "w2 [1, 4)" in head
    row = next(line for line in text.splitlines() if line.strip().startswith("ptsc "))
    assert "0.00/0.00/0.00*" in row and "not reached" in row and "n/a" not in row
    assert "* w1 cut by the horizon" in text
    assert "not reached (start after the horizon): w2" in text


def test_a_window_cut_after_its_start():
    text = summary_table(_metrics(2.0, [1.0, 0.5]))
    head = text.splitlines()[0]
    assert "w1 [0, 1) tol/strict/cert" in head and "w2 [1, 2) of [1, 4)" in head
    assert "0.50/0.50/0.50*" in text and "not reached" not in text


def test_complete_windows_have_no_marks():
    text = summary_table(_metrics(4.0, [1.0, 1.0]))
    assert "*" not in text and "not reached" not in text and "cut" not in text


def test_lines_stay_short_and_the_gp_report_is_split():
    text = summary_table(_metrics(0.3, [0.0, None]))
    assert max(len(line) for line in text.splitlines()) <= 120, text
    gp = [line for line in text.splitlines() if line.startswith("GP")]
    assert len(gp) == 3 and "worst |d - mu|/eta at the check points = 0.758" in gp[2]
    assert "not Lemma 1's probability" in gp[1] and "required" not in text


def test_gp_lines_name_the_certified_bracket_and_the_spot_check():
    m = _metrics(4.0, [1.0, 1.0])
    m["gp"]["worst_ratio"].update(lower=0.282, lower_run=3, lower_input=[1.95, -6.27], upper=0.31)
    m["gp"]["uniform_check"] = {
        "ratio_quantiles_box": {"median": [0.01], "q90": [0.03], "q99": [0.1]}
    }
    text = summary_table(m)
    assert "certified (upper bound of the worst ratio <= 1): held in 1.00 of runs" in text
    assert "attained 0.282" in text and "certified <= 0.31" in text
    assert "median / 90% / 99% per output: 0.01 / 0.03 / 0.1" in text
    m["gp"]["worst_ratio"] = {"value": 0.3, "run": 0, "output": 0, "input": [0.0] * 7}
    spot = {"points": 4224, "volume_fraction_within_lengthscale": 0.0123}
    m["gp"]["uniform_check"] = {"spot_check": spot}
    text = summary_table(m)
    assert "spot check (4224 points, 0.012 of the box volume within one lengthscale" in text
    assert "uniform coverage" not in text
    assert max(len(line) for line in text.splitlines()) <= 120, text
