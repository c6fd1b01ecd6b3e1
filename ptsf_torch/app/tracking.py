"""Experiment tracking (app layer): a Hydra callback that logs each finished job's metrics and
figures to TensorBoard.

Enabled per command line, next to the config's run-folder lock callback::

    python -m ptsf_torch.train -m +experiment=two_link safety.alpha=100,400 +hydra/callbacks=tensorboard

(``conf/hydra/callbacks/tensorboard.yaml``; the same as
``+hydra.callbacks.tensorboard._target_=ptsf_torch.app.tracking.TensorBoardCallback``). In
``on_job_end`` the callback reads the job's ``metrics.json``, only if it is complete
(``"complete": true``, the marker the study writes last), and writes one TensorBoard run per
job: the scalars of :func:`scalars`, the job's PNG figures as images and the job's overrides as
hyperparameters (TensorBoard's HParams tab). The callback runs where the job runs (in a launcher's
worker process too) and never fails a job: Hydra turns a callback's exception into a warning.
A re-run whose metrics.json is unchanged (a job skipped by ``skip_finished``) logs nothing again.

``tensorboard`` is an optional dependency (the ``tracking`` extra); its absence is reported
when the callback is constructed, before any job runs.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import struct
from pathlib import Path
from typing import Any

from ptsf_torch.core.exceptions import PTSFError

try:  # Hydra is a dependency of the app layer only
    from hydra.experimental.callback import Callback as _Callback
except ImportError:  # pragma: no cover
    _Callback = object

__all__ = ["TrackingUnavailable", "TensorBoardCallback", "scalars", "hyperparameters"]

log = logging.getLogger("ptsf_torch")

#: the folder, under the sweep's (or a single run's) folder, that holds the TensorBoard runs
DEFAULT_DIR = "tensorboard"
#: the file in a TensorBoard run folder holding the sha256 of the metrics.json it logged
LOGGED_MARK = ".ptsf_logged"
_RATE_KINDS = ("ptsf_rate", "ptsf_rate_strict", "ptsf_rate_certified")
_PER_CONTROLLER = ("tracking_rmse", "max_abs_u", "qp_infeasible_steps", "qp_failed_steps")
_GP_SCALARS = ("uniform_coverage", "pointwise_coverage", "trajectory_uniform_coverage")
#: PNG colour type (IHDR) -> channels, TensorBoard's image colorspace
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}


class TrackingUnavailable(PTSFError, ImportError):
    """The tracker's package is not installed (the ``tracking`` extra)."""


# --- what is logged -------------------------------------------------------------------------------
def _number(value) -> float | None:
    """``value`` as a finite float (a boolean as 0 or 1); None for anything else (null, a list,
    a string, inf, nan)."""
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float) and math.isfinite(value):
        return float(value)
    return None


def scalars(metrics: dict) -> dict[str, float]:
    """The scalars of one job's metrics.json, by TensorBoard tag (``<group>/<name>``).

    Per controller ``<c>/ptsf_rate_w<k>`` (and ``_strict_``, ``_certified_``; window k = 1, 2,
    ...), ``<c>/min_h`` (the minimum over barriers), ``<c>/tracking_rmse``, ``<c>/max_abs_u``,
    ``<c>/qp_infeasible_steps``, ``<c>/qp_failed_steps``; ``gp/uniform_coverage``,
    ``gp/pointwise_coverage``, ``gp/trajectory_uniform_coverage``, ``gp/test_rmse_<i>`` (output
    i = 1, 2, ...); ``timings_s/<phase>``. Values that are not finite numbers (a window the
    horizon did not reach: null) are left out, so every tag holds a real value.
    """
    out: dict[str, Any] = {}
    for name, c in (metrics.get("controllers") or {}).items():
        for kind in _RATE_KINDS:
            for k, rate in enumerate(c.get(kind) or []):
                out[f"{name}/{kind}_w{k + 1}"] = rate
        hs = [h for h in (_number(v) for v in c.get("min_h") or []) if h is not None]
        out[f"{name}/min_h"] = min(hs) if hs else None
        for key in _PER_CONTROLLER:
            out[f"{name}/{key}"] = c.get(key)
    gp = metrics.get("gp") if isinstance(metrics.get("gp"), dict) else {}
    for key in _GP_SCALARS:
        out[f"gp/{key}"] = gp.get(key)
    for i, rmse in enumerate(gp.get("test_rmse") or []):
        out[f"gp/test_rmse_{i + 1}"] = rmse
    for phase, seconds in (metrics.get("timings_s") or {}).items():
        out[f"timings_s/{phase}"] = seconds
    return {tag: v for tag, v in ((t, _number(v)) for t, v in out.items()) if v is not None}


def hyperparameters(overrides: list[str]) -> dict[str, bool | int | float | str]:
    """A job's override strings (``key=value``) as TensorBoard hyperparameters: numbers and
    booleans as such, anything else as its text (``+experiment=two_link`` -> ``experiment:
    "two_link"``)."""
    out: dict[str, bool | int | float | str] = {}
    for text in overrides:
        key, _, value = text.partition("=")
        out[key.lstrip("+~")] = _parsed(value)
    return out


def _parsed(text: str) -> bool | int | float | str:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


# --- the callback ---------------------------------------------------------------------------------
def _require_tensorboard():
    """torch's SummaryWriter and TensorBoard's Summary proto, or TrackingUnavailable."""
    try:
        from tensorboard.compat.proto.summary_pb2 import Summary
        from torch.utils.tensorboard import SummaryWriter
        from torch.utils.tensorboard.summary import hparams
    except ImportError as err:
        missing = f"{type(err).__name__}: {err.name or err}"
        raise TrackingUnavailable(
            "TensorBoardCallback: expected the tensorboard package, the tracking extra: "
            f'pip install "ptsf_torch[tracking]" (got {missing})'
        ) from None
    return SummaryWriter, Summary, hparams


class TensorBoardCallback(_Callback):
    """Hydra callback: each finished job's metrics, figures and overrides as one TensorBoard run.

    ``log_dir``: the folder of the runs; None: ``<sweep dir>/tensorboard`` in a ``-m`` sweep (one
    run per job, named by the job's subfolder, e.g. ``0``, ``1``) and ``<run dir>/tensorboard``
    for a single run (the run named by its folder's name). ``images``: also log the job's
    ``*.png`` figures (``output.figures``); ``hparams``: also log the overrides as
    hyperparameters, with the scalars as their metrics. View with ``tensorboard --logdir <dir>``.
    Raises TrackingUnavailable at construction when ``tensorboard`` is not installed.
    """

    def __init__(
        self, log_dir: str | None = None, *, images: bool = True, hparams: bool = True
    ) -> None:
        _require_tensorboard()
        self.log_dir = None if log_dir is None else str(log_dir)
        self.images = bool(images)
        self.hparams = bool(hparams)

    def on_job_end(self, config, job_return=None, **kwargs) -> None:
        from hydra.core.utils import JobStatus

        if job_return is not None and job_return.status == JobStatus.FAILED:
            return
        job_dir = _job_folder(config)
        if job_dir is not None:
            self.log_job(job_dir, *self._run_of(config, job_dir))

    def _run_of(self, config, job_dir: Path) -> tuple[Path, str]:
        """(folder of the TensorBoard runs, this job's run name)."""
        from hydra.types import RunMode
        from omegaconf import OmegaConf

        sweep = OmegaConf.select(config, "hydra.sweep.dir", default=None)
        if OmegaConf.select(config, "hydra.mode", default=None) == RunMode.MULTIRUN and sweep:
            root = Path(str(sweep)).absolute()
            name = job_dir.relative_to(root).as_posix() if job_dir.is_relative_to(root) else None
            name = name or job_dir.name
        else:
            root, name = job_dir, job_dir.name
        return (root / DEFAULT_DIR if self.log_dir is None else Path(self.log_dir)), name

    def log_job(self, job_dir: Path, log_root: Path, run_name: str) -> Path | None:
        """Log the job in ``job_dir`` as the run ``log_root/run_name``; returns the run's folder,
        or None where nothing was logged (metrics.json missing or incomplete, or already
        logged unchanged)."""
        raw, metrics = _complete_metrics(job_dir / "metrics.json")
        if metrics is None:
            log.info("tensorboard: %s has no complete metrics.json, nothing logged", job_dir)
            return None
        run_dir = Path(log_root) / run_name
        digest = hashlib.sha256(raw).hexdigest()
        mark = run_dir / LOGGED_MARK
        if mark.is_file() and mark.read_text().strip() == digest:
            return None
        self._write(run_dir, job_dir, metrics)
        mark.write_text(digest + "\n")
        log.info("tensorboard: logged %s as %s", job_dir, run_dir)
        return run_dir

    def _write(self, run_dir: Path, job_dir: Path, metrics: dict) -> None:
        SummaryWriter, Summary, hparams = _require_tensorboard()
        values = scalars(metrics)
        with SummaryWriter(log_dir=str(run_dir)) as writer:
            overrides = ((metrics.get("job") or {}).get("overrides")) or []
            if self.hparams and overrides:
                for summary in hparams(hyperparameters(overrides), values):
                    writer.file_writer.add_summary(summary)
            for tag, value in values.items():
                writer.add_scalar(tag, value, global_step=0)
            if self.images:
                for png in sorted(job_dir.glob("*.png")):
                    image = _png_image(Summary, png)
                    if image is not None:
                        writer.file_writer.add_summary(image, global_step=0)


def _job_folder(config) -> Path | None:
    from omegaconf import OmegaConf

    path = OmegaConf.select(config, "hydra.runtime.output_dir", default=None)
    return None if path is None else Path(str(path)).absolute()


def _complete_metrics(path: Path) -> tuple[bytes, dict | None]:
    """(the file's bytes, its metrics) where it is a complete metrics.json, else (b"", None)."""
    try:
        raw = path.read_bytes()
        metrics = json.loads(raw)
    except (OSError, ValueError):
        return b"", None
    if not isinstance(metrics, dict) or metrics.get("complete") is not True:
        return b"", None
    return raw, metrics


def _png_image(Summary, path: Path):
    """An image summary holding the PNG file's bytes as they are (no decoding); None for a file
    that is no PNG. The tag is the file's stem (``figures/<stem>``)."""
    data = path.read_bytes()
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", data[16:24])
    channels = _PNG_CHANNELS.get(data[25], 3)
    image = Summary.Image(
        height=height, width=width, colorspace=channels, encoded_image_string=data
    )
    return Summary(value=[Summary.Value(tag=f"figures/{path.stem}", image=image)])
