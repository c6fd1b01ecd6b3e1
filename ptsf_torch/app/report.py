"""Aggregate the jobs of a Hydra sweep into one table: ``python -m ptsf_torch.report <dir>``.

A sweep directory (``multirun/<date>/<time>`` or ``hydra.sweep.dir``) holds one folder per job with
``.hydra/overrides.yaml`` and either ``metrics.json`` (finished) or ``error.json`` (failed, written
by ``ptsf_torch.app.train.main``); a job folder with neither, or a job of the sweep that never started
(expanded from ``multirun.yaml``), is *missing*. ``collect`` returns one flat dict per job:

- ``job`` (folder relative to the sweep dir, or the job number of a job that never started),
  ``status`` (``finished`` | ``failed`` | ``missing`` | ``incomplete``: a metrics.json without
  ``"complete": true``, the marker written last, or one that is not valid JSON; its metrics are
  not read), ``error`` (``Type: message`` of a failed job);
- one column per swept key (override keys that take several values, or that the sweep declared
  as a sweep), value parsed as int / float / string;
- per controller ``<name>.ptsf_rate_w<k>``, ``<name>.ptsf_rate_strict_w<k>`` and
  ``<name>.ptsf_rate_certified_w<k>`` (window k = 1, 2, ...), ``<name>.min_h`` (minimum over
  barriers of min_h), ``<name>.tracking_rmse``, ``<name>.qp_infeasible_steps``;
  ``gp.uniform_coverage``, ``gp.trajectory_uniform_coverage``, ``gp.pointwise_coverage`` and
  ``time_s`` (total wall time);
- metadata that is not a table column: ``overrides`` (the job's override strings) and
  ``filtered_controllers`` (controllers with a safety filter, from ``.hydra/config.yaml``).

``write_report`` writes ``report.csv`` (every column), ``report.md`` (a table of the jobs and
one per controller) and one ``report_<key>.png`` per swept key (the headline metric against that
key, mean over the other keys plus every job as a dot; the default, ``ptsf_rate_last``, is the
rate of the last window each job's horizon reached). Reading
results needs neither Hydra's app nor a config; only the expansion of never-started jobs uses
Hydra's override parser when it is installed.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from pathlib import Path

import yaml

__all__ = ["collect", "swept_keys", "columns", "compact_table", "write_report", "main"]

FINISHED, FAILED, MISSING = "finished", "failed", "missing"
#: a metrics.json without ``"complete": true``, the marker that ptsf_torch.study writes last: an
#: interrupted or foreign write, not a finished job
INCOMPLETE = "incomplete"
META = ("overrides", "filtered_controllers")  # row keys that are no table column
DEFAULT_METRIC = "ptsf_rate_last"
_PER_CONTROLLER = ("ptsf_rate_w", "min_h", "tracking_rmse", "qp_infeasible_steps")
_RATE_KINDS = ("ptsf_rate", "ptsf_rate_strict", "ptsf_rate_certified")


# --- reading ------------------------------------------------------------------------------------
def _key(override: str) -> str:
    """``+experiment=x`` -> ``experiment``; ``~a.b`` -> ``a.b``."""
    return override.split("=", 1)[0].lstrip("+~")


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("null", "none"):
        return None
    return text


def _params(overrides: list[str]) -> dict:
    return {_key(o): _value(o.split("=", 1)[1]) if "=" in o else None for o in overrides}


def _natural(path: Path):
    return [(0, int(p), "") if p.isdigit() else (1, 0, p) for p in path.parts]


def _job_dirs(root: Path) -> list[Path]:
    found = {p.parent.parent for p in root.rglob(".hydra/overrides.yaml")}
    jobs = {d for d in found if d != root and ".submitit" not in d.relative_to(root).parts}
    if not jobs and root in found:  # a single run's folder: one job, "."
        return [root]
    return sorted(jobs, key=lambda d: _natural(d.relative_to(root)))


def _load_yaml(path: Path):
    try:
        return yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return None


def _load_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _finite_min(values) -> float | None:
    vals = [float(v) for v in values or [] if v is not None]
    return min(vals) if vals else None


def _metric_columns(metrics: dict) -> dict:
    out = {}
    for name, c in (metrics.get("controllers") or {}).items():
        for kind in ("ptsf_rate", "ptsf_rate_strict", "ptsf_rate_certified"):
            for k, rate in enumerate(c.get(kind) or []):
                out[f"{name}.{kind}_w{k + 1}"] = rate
        out[f"{name}.min_h"] = _finite_min(c.get("min_h"))
        out[f"{name}.tracking_rmse"] = c.get("tracking_rmse")
        out[f"{name}.qp_infeasible_steps"] = c.get("qp_infeasible_steps")
    gp = metrics.get("gp")
    if isinstance(gp, dict):
        for key in ("uniform_coverage", "trajectory_uniform_coverage", "pointwise_coverage"):
            if key in gp:
                out[f"gp.{key}"] = gp[key]
    total = (metrics.get("timings_s") or {}).get("total")
    if total is not None:
        out["time_s"] = total
    return out


def _filtered(job_dir: Path, metrics: dict | None) -> list[str]:
    cfg = _load_yaml(job_dir / ".hydra" / "config.yaml")
    ctrls = (cfg or {}).get("controllers") if isinstance(cfg, dict) else None
    if isinstance(ctrls, dict):
        return [n for n, node in ctrls.items() if isinstance(node, dict) and node.get("filter")]
    names = list((metrics or {}).get("controllers") or {})
    return [n for n in names if n != "nominal"]


def _read_job(root: Path, job_dir: Path) -> dict:
    overrides = [str(o) for o in (_load_yaml(job_dir / ".hydra" / "overrides.yaml") or [])]
    row = {"job": job_dir.relative_to(root).as_posix(), "status": MISSING, "error": None}
    row["overrides"] = overrides
    error = _load_json(job_dir / "error.json")
    metrics = _load_json(job_dir / "metrics.json")
    if isinstance(error, dict):  # error.json always belongs to the latest attempt
        row["status"] = FAILED
        row["error"] = f"{error.get('error_type', 'Error')}: {error.get('message', '')}"
    elif isinstance(metrics, dict) and metrics.get("complete") is True:
        row["status"] = FINISHED
        row.update(_metric_columns(metrics))
    elif (job_dir / "metrics.json").is_file():
        row["status"] = INCOMPLETE
    row["filtered_controllers"] = _filtered(job_dir, metrics if isinstance(metrics, dict) else None)
    return row


def _sweep_spec(root: Path) -> tuple[list[list[str]], set[str]]:
    """Every job's overrides and the swept keys, expanded from multirun.yaml like Hydra's basic
    sweeper does; ([], set()) when that is not possible."""
    cfg = _load_yaml(root / "multirun.yaml")
    try:
        hydra_cfg = cfg["hydra"]
        sweeper = hydra_cfg.get("sweeper") or {}
        if "BasicSweeper" not in str(sweeper.get("_target_", "")):
            return [], set()
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        params = [f"{k}={v}" for k, v in (sweeper.get("params") or {}).items()]
        params += [str(o) for o in hydra_cfg["overrides"]["task"]]
        parsed = OverridesParser.create().parse_overrides(params)
        swept = {_key(o.input_line) for o in parsed if o.is_sweep_override()}
        batches = BasicSweeper.split_arguments(parsed, None)
        return [job for batch in batches for job in batch], swept
    except Exception:  # no Hydra, an unknown sweeper or a sweep spec we cannot expand
        return [], set()


def swept_keys(rows: list[dict], declared=()) -> list[str]:
    """Override keys that vary across the rows (plus the declared sweep keys), in override order."""
    values: dict[str, set] = {}
    for row in rows:
        for key, val in _params(row.get("overrides") or []).items():
            values.setdefault(key, set()).add(repr(val))
    return [k for k, v in values.items() if len(v) > 1 or k in set(declared)]


def collect(path) -> list[dict]:
    """One flat dict per job of the sweep in ``path`` (see the module docstring)."""
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"sweep directory: expected an existing folder (got {str(root)!r})")
    rows = [_read_job(root, d) for d in _job_dirs(root)]
    expected, declared = _sweep_spec(root)
    seen = {tuple(sorted(r["overrides"])) for r in rows}
    for num, job in enumerate(expected):
        if tuple(sorted(job)) not in seen:
            rows.append(
                {
                    "job": str(num),
                    "status": MISSING,
                    "error": None,
                    "overrides": list(job),
                    "filtered_controllers": [],
                }
            )
    keys = swept_keys(rows, declared)
    for row in rows:
        params = _params(row["overrides"])
        for key in keys:
            row.setdefault(key, params.get(key))
    rows.sort(key=lambda r: _natural(Path(r["job"])))
    return [_reorder(row, keys) for row in rows]


def _reorder(row: dict, keys: list[str]) -> dict:
    first = ["job", "status", *keys]
    out = {k: row[k] for k in first if k in row}
    out.update({k: v for k, v in row.items() if k not in out and k != "error"})
    out["error"] = row.get("error")
    return out


def columns(rows: list[dict]) -> list[str]:
    """Table columns: job, status, swept keys, metrics (first-seen order), error."""
    cols: list[str] = []
    for row in rows:
        cols += [k for k in row if k not in cols and k not in META and k != "error"]
    return cols + ["error"]


# --- writing ------------------------------------------------------------------------------------
def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


#: first characters that make a spreadsheet read a CSV cell as a formula (OWASP, CSV injection)
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def _csv_cell(value):
    """``value`` as a CSV cell that a spreadsheet cannot run: a text cell starting with one of
    _FORMULA_START (an override value like ``=HYPERLINK(...)``, a key, an error message) gets a
    leading single quote; numbers stay numbers (-0.5 is written as -0.5), None is empty."""
    if value is None:
        return ""
    if isinstance(value, (bool, int, float)):
        return value
    text = str(value)
    if text.startswith(_FORMULA_START) and not _is_number(text):
        return "'" + text
    return text


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _write_csv(path: Path, rows: list[dict], cols: list[str]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([_csv_cell(c) for c in cols])
        for row in rows:
            writer.writerow([_csv_cell(row.get(c)) for c in cols])


def _md_cell(value) -> str:
    return _fmt(value).replace("|", "\\|").replace("\n", " ")


def _md_table(head: list[str], body: list[list]) -> list[str]:
    return [
        "| " + " | ".join(head) + " |",
        "|" + "|".join("---" for _ in head) + "|",
        *("| " + " | ".join(_md_cell(v) for v in row) + " |" for row in body),
    ]


def _write_md(path: Path, rows: list[dict], cols: list[str], title: str) -> None:
    """report.md: the jobs (status, swept keys, GP checks, time, error), then one table per
    controller (its tol/strict/cert rates per window, min h, RMSE, infeasible steps); every
    column is in report.csv."""
    counts = {
        s: sum(r["status"] == s for r in rows) for s in (FINISHED, FAILED, MISSING, INCOMPLETE)
    }
    keys = [c for c in cols if c in _keys_of(rows)]
    job_cols = ["job", "status", *keys, *(c for c in cols if c.startswith("gp.")), "time_s"]
    job_cols = [c for c in job_cols if c in cols] + ["error"]
    lines = [
        f"# Sweep report: {title}",
        "",
        f"{len(rows)} jobs: " + ", ".join(f"{n} {s}" for s, n in counts.items()),
        "",
        "## Jobs",
        "",
        *_md_table(job_cols, [[r.get(c) for c in job_cols] for r in rows]),
    ]
    for ctrl in _controllers(rows):
        windows = max((len(_window_rates(r, ctrl)) for r in rows), default=0)
        head = ["job", *keys, *(f"w{k + 1} tol/strict/cert" for k in range(windows))]
        head += ["min h", "RMSE", "infeas. steps"]
        body = []
        for r in rows:
            if r["status"] != FINISHED:
                continue
            triples = zip(*(_window_rates(r, ctrl, kind) for kind in _RATE_KINDS))
            rates = ["/".join(_rate(v) for _, v in triple) for triple in triples]
            tail = [r.get(f"{ctrl}.{m}") for m in ("min_h", "tracking_rmse", "qp_infeasible_steps")]
            body.append([r["job"], *(r.get(k) for k in keys), *rates, *tail])
        lines += ["", f"## {ctrl}", "", *_md_table(head, body)]
    path.write_text("\n".join(lines) + "\n")


def _controllers(rows: list[dict]) -> list[str]:
    """Every controller with a column in the rows, in first-seen order."""
    out: list[str] = []
    for r in rows:
        for k in r:
            m = re.fullmatch(r"(.+)\.ptsf_rate_w\d+", k)
            if m and m[1] not in out:
                out.append(m[1])
    return out


def _series(rows: list[dict], metric: str) -> dict[str, list]:
    """Label -> the metric's value per row (None where absent)."""
    cols = columns(rows)
    if metric in cols:
        return {metric: [r.get(metric) for r in rows]}
    ctrls: list[str] = []
    for r in rows:
        ctrls += [c for c in r.get("filtered_controllers") or [] if c not in ctrls]
    out = {}
    for c in ctrls:
        if metric == DEFAULT_METRIC:
            found = [_last_reached(r, c) for r in rows]
            vals = [None if f is None else f[1] for f in found]
            known = any(f is not None for f in found)
        else:
            vals = [r.get(f"{c}.{metric}") for r in rows]
            known = any(f"{c}.{metric}" in r for r in rows)
        if known:  # a window beyond the horizon has no rate (None): an empty series, no error
            out[c] = vals
    if not out:
        raise ValueError(
            f"metric: expected a column or a per-controller metric ({DEFAULT_METRIC}, "
            f"ptsf_rate_w<k>, {', '.join(_PER_CONTROLLER[1:])}) (got {metric!r})"
        )
    return out


def _window_rates(row: dict, controller: str, kind: str = "ptsf_rate") -> list[tuple[int, object]]:
    """(k, rate) of every window k = 1, 2, ... of ``controller`` in a row, in window order."""
    found = [re.fullmatch(rf"{re.escape(controller)}\.{kind}_w(\d+)", k) for k in row]
    return sorted((int(m[1]), row[m.group(0)]) for m in found if m)


def _last_reached(row: dict, controller: str) -> tuple[int, float] | None:
    """(k, rate) of the last window of ``controller`` that has a rate (reached by the horizon),
    None if none has: a sweep whose horizon ends before the last window is plotted by the last
    window it reached."""
    rated = [(k, v) for k, v in _window_rates(row, controller) if v is not None]
    return rated[-1] if rated else None


def _last_windows_note(rows: list[dict], series: dict) -> str:
    """Which windows ``ptsf_rate_last`` took, e.g. ``w1`` or ``w1, w2``, for the plot's title."""
    ks = sorted({f[0] for r in rows for c in series if (f := _last_reached(r, c)) is not None})
    return ", ".join(f"w{k}" for k in ks)


def _plot(path: Path, rows: list[dict], key: str, metric: str, series: dict) -> None:
    _plot_figure(rows, key, metric, series).savefig(path, dpi=120, bbox_inches="tight")


def _plot_figure(rows: list[dict], key: str, metric: str, series: dict):
    """``metric`` against the levels of ``key``: per series (controller) the mean over the other
    keys (line) and every job (dots), in the run figures' styles (plots.STYLES); for
    ``ptsf_rate_last`` the title names the windows it took."""
    from matplotlib.figure import Figure

    from ptsf_torch.study.plots import controller_styles, legend_outside, metric_label

    levels = list({repr(r.get(key)): r.get(key) for r in rows}.values())
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in levels)
    levels.sort(key=(lambda v: v) if numeric else str)
    pos = {repr(v): i for i, v in enumerate(levels)}
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot()
    styles = controller_styles(list(series))
    plotted = False
    for label, vals in series.items():
        pts = [
            (pos[repr(r.get(key))], float(v))
            for r, v in zip(rows, vals)
            if v is not None and not math.isnan(float(v))
        ]
        if not pts:
            continue
        means = [
            (i, sum(at) / len(at))
            for i in range(len(levels))
            if (at := [v for p, v in pts if p == i])
        ]
        st = styles[label]
        ax.plot(
            [i for i, _ in means],
            [m for _, m in means],
            marker=st.marker or "o",
            color=st.color,
            ls=st.linestyle,
            label=f"{st.label} (mean)",
        )
        ax.scatter([p for p, _ in pts], [v for _, v in pts], color=st.color, alpha=0.35)
        plotted = True
    ax.set_xticks(range(len(levels)), [_fmt(v) for v in levels])
    ax.set_xlim(-0.5, len(levels) - 0.5)
    ax.set_xlabel(key)
    label = metric_label(metric)
    if metric == DEFAULT_METRIC and (note := _last_windows_note(rows, series)):
        label += f" ({note})"
    ax.set_ylabel(label)
    ax.set_title(f"{label} vs {key} (mean over the other keys; dots: jobs)", fontsize=10)
    ax.grid(alpha=0.3)
    if plotted:
        legend_outside(ax)
    else:
        ax.text(
            0.5,
            0.5,
            f"no finite values of {metric} (python -m ptsf_torch.report --metric ...)",
            transform=ax.transAxes,
            ha="center",
        )
    return fig


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", name)


def write_report(path, metric: str = DEFAULT_METRIC, plots: bool = True, *, out_dir=None) -> dict:
    """Collect the sweep in ``path`` and write report.csv, report.md and report_<key>.png into
    ``out_dir`` (default: ``path``).

    ``metric``: a table column (e.g. ``gp.uniform_coverage``, ``gp.trajectory_uniform_coverage``, ``gp.pointwise_coverage``) or a per-controller metric plotted for
    every filtered controller (``ptsf_rate_last`` = the last window the horizon reached,
    ``ptsf_rate_w1``, ``min_h``, ``tracking_rmse``, ``qp_infeasible_steps``). Returns ``{"rows", "columns", "files"}``.
    """
    root = Path(path)
    dest = root if out_dir is None else Path(out_dir)
    dest.mkdir(parents=True, exist_ok=True)
    rows = collect(root)
    cols = columns(rows)
    files = [dest / "report.csv", dest / "report.md"]
    _write_csv(files[0], rows, cols)
    _write_md(files[1], rows, cols, root.as_posix())
    if plots:
        done = [r for r in rows if r["status"] == FINISHED]
        params = _keys_of(rows)
        keys = [k for k in cols if k in params and k not in ("job", "status", "error")]
        if done:
            series = _series(done, metric)
            for key in keys:
                png = dest / f"report_{_safe(key)}.png"
                _plot(png, done, key, metric, series)
                files.append(png)
    return {"rows": rows, "columns": cols, "files": files}


def compact_table(rows: list[dict], kind: str = "ptsf_rate_strict") -> str:
    """The console view of a sweep: one line per job with its status, swept keys and, per
    filtered controller, the ``kind`` rate of every window joined by '/' (the wide table with
    every column is report.md / report.csv)."""
    keys = [k for k in columns(rows) if k in _keys_of(rows)]
    ctrls: list[str] = []
    for r in rows:
        ctrls += [c for c in r.get("filtered_controllers") or [] if c not in ctrls]
    head = ["job", "status", *keys, *(f"{c} {kind.replace('ptsf_rate', 'rate')}" for c in ctrls)]
    body = []
    for r in rows:
        cells = [str(r["job"]), r["status"], *(_fmt(r.get(k)) for k in keys)]
        for c in ctrls:
            found = [re.fullmatch(rf"{re.escape(c)}\.{kind}_w(\d+)", k) for k in r]
            rates = [r[m.group(0)] for m in sorted(filter(None, found), key=lambda m: int(m[1]))]
            cells.append("/".join(map(_rate, rates)))
        body.append(cells)
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    fmt = lambda cells: "  ".join(x.rjust(w) for x, w in zip(cells, widths))  # noqa: E731
    return "\n".join([fmt(head), "  ".join("-" * w for w in widths), *map(fmt, body)])


def _rate(value) -> str:
    """A rate of the console table; ``n/a`` for a window without a rate (beyond the horizon)."""
    return "n/a" if value is None else f"{value:.2f}"


def _keys_of(rows: list[dict]) -> set[str]:
    keys = set()
    for r in rows:
        keys |= set(_params(r.get("overrides") or []))
    return keys


# --- command line -------------------------------------------------------------------------------
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ptsf_torch.report",
        description="Aggregate a Hydra sweep of ptsf_torch.app.train into report.csv, report.md and "
        "report_<key>.png (written into the sweep directory).",
    )
    parser.add_argument("sweep_dir", type=Path, help="multirun directory (hydra.sweep.dir)")
    parser.add_argument(
        "--metric",
        default=DEFAULT_METRIC,
        help="plotted metric: a column or a per-controller metric (default: %(default)s, the "
        "PTSf rate of the last window the horizon reached, for every filtered controller)",
    )
    parser.add_argument("--no-plots", action="store_true", help="tables only")
    parser.add_argument(
        "--out", type=Path, default=None, help="folder for the report files (default: sweep_dir)"
    )
    parser.add_argument(
        "--strict", action="store_true", help="exit with status 1 if a job failed or is missing"
    )
    args = parser.parse_args(argv)
    if not args.sweep_dir.is_dir():
        parser.error(f"sweep_dir: expected an existing folder (got {str(args.sweep_dir)!r})")
    dest = args.out if args.out is not None else args.sweep_dir
    try:
        out = write_report(args.sweep_dir, args.metric, plots=not args.no_plots, out_dir=dest)
    except ValueError as err:
        parser.error(str(err))
    except OSError as err:
        parser.error(
            f"--out: expected a folder the report can be written into (got {str(dest)!r}: "
            f"{err.strerror or err}); pass --out DIR for a read-only sweep folder"
        )
    rows = out["rows"]
    counts = {
        s: sum(r["status"] == s for r in rows) for s in (FINISHED, FAILED, MISSING, INCOMPLETE)
    }
    print(compact_table(rows))
    print(f"{len(rows)} jobs: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    for r in rows:
        if r.get("error"):
            print(f"job {r['job']}: {r['error'].splitlines()[0][:200]}")
    print("strict PTSf rate per window; every column: " + ", ".join(str(f) for f in out["files"]))
    return int(args.strict and any(r["status"] != FINISHED for r in out["rows"]))


if __name__ == "__main__":
    sys.exit(main())
