"""A Monte Carlo study as one object: ``Study`` (setup + controllers + how the GP is learned +
what is written) and ``Study.run() -> Results``. No config here: ``ptsf_torch.build(cfg)``
(app.compose) makes a Study from a config; a plain-Python user may also build one by hand.

    study = ptsf_torch.build(cfg)          # or Study(setup=..., controllers=..., ...)
    results = study.run("out/")            # metrics.json, rollouts.npz, figures, gp.pt
    results.rates("ptsgpc")                # {"tolerant": [w1, w2], "strict": [...], ...}
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from ptsf_torch.control.controllers import ControllerSpec
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.integrity import file_sha256
from ptsf_torch.core.io import atomic_write_json
from ptsf_torch.core.memory import peak_rss_gib
from ptsf_torch.core.parallel import worker_count
from ptsf_torch.core.progress import phase
from ptsf_torch.core.seeding import seeded
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.gp import MultiOutputGP
from ptsf_torch.learning.health import enforce, gp_health
from ptsf_torch.sim.rollout import Rollout
from ptsf_torch.study.experiment import (
    MonteCarloSetup,
    gp_quality,
    plant_record,
    run_controllers,
    write_results,
)
from ptsf_torch.study.margin import margin_report, prepare_margin

__all__ = ["LearnedGP", "OutputOptions", "QualityOptions", "Results", "Study"]


class LearnedGP(NamedTuple):
    """A trained GP, its error bound, the marginal-likelihood losses of the fit (empty: fixed
    hyperparameters or a cache hit) and whether this call fitted the hyperparameters."""

    gp: MultiOutputGP
    bound: ErrorBound
    losses: list[float]
    fitted: bool = False


@dataclass(frozen=True)
class QualityOptions:
    """The GP report before any rollout (experiment.gp_quality): ``test_points`` random points
    per run for the pointwise errors, the uniform check on a ``check_resolution``-per-axis grid
    (inputs of dim <= 3) or ``check_points`` points, ``seed`` for both; ``on_failure`` of the
    health checks ("raise" | "warn", learning.health.enforce)."""

    test_points: int = 500
    check_resolution: int = 301
    check_points: int = 65536
    seed: int = 0
    #: options of the certified bracket of the worst ratio (learning.ratio_bound.bracket:
    #: enabled, rtol, max_points, ...); None: its defaults
    certify: dict | None = None
    on_failure: str = "raise"


@dataclass(frozen=True)
class OutputOptions:
    """What a run writes besides metrics.json: rollouts.npz (``save_arrays``, floats as
    ``array_dtype``), figures in ``formats`` showing ``plot_runs`` runs, an animation."""

    save_arrays: bool = True
    figures: bool = True
    formats: tuple[str, ...] = ("png", "pdf")
    plot_runs: int = 100
    animation: bool = False
    array_dtype: str = "float32"


@dataclass
class Results:
    """What :meth:`Study.run` returns: the metrics dict (= metrics.json), the rollouts (a
    mapping controller -> Rollout, batch by batch when the study is batched), the figure files
    and the folder that holds them."""

    metrics: dict
    rollouts: Mapping[str, Rollout]
    out_dir: Path
    figures: list[str] = field(default_factory=list)

    def rates(self, controller: str) -> dict[str, list[float]]:
        """The PTSf rates of ``controller`` per window: tolerant, strict and certified
        (Definitions 1-2, sim.metrics)."""
        try:
            c = self.metrics["controllers"][controller]
        except KeyError:
            names = sorted(self.metrics["controllers"])
            raise ConfigError(expected("controller", f"one of {names}", controller)) from None
        return {
            "tolerant": c["ptsf_rate"],
            "strict": c["ptsf_rate_strict"],
            "certified": c["ptsf_rate_certified"],
        }


@dataclass
class Study:
    """One Monte Carlo study: ``setup`` (system, d, reference, nominal, barrier, windows, QP
    options, x0, ...), the ``controllers`` to compare, ``learner`` (trains the GP and its bound;
    None when no controller uses the GP), the GP report's options, the outputs and ``meta``
    (provenance written at the top of metrics.json)."""

    setup: MonteCarloSetup
    controllers: dict[str, ControllerSpec]
    learner: Callable[[], LearnedGP] | None = None
    quality: QualityOptions = QualityOptions()
    output: OutputOptions = OutputOptions()
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.controllers:
            raise ConfigError(expected("controllers", "at least one controller", {}))
        if self.needs_gp and self.learner is None:
            raise ConfigError(
                expected("learner", "a GP learner: a controller uses model 'gp'", None)
            )

    @property
    def needs_gp(self) -> bool:
        return any(spec.model == "gp" for spec in self.controllers.values())

    def learn(self) -> LearnedGP:
        """Train the GP and its bound into ``setup`` (setup.gp, setup.bound); no report."""
        start = time.perf_counter()
        with phase("GP: data and fit"):
            learned = self.learner()
        self.setup.gp, self.setup.bound = learned.gp, learned.bound
        self.setup.timings["gp_training"] = time.perf_counter() - start
        return learned

    def run(self, out_dir: str | Path, *, meta: dict | None = None) -> Results:
        """Learn (if a controller needs the GP), check the GP's quality and health before any
        rollout, simulate every controller, write metrics.json (once, complete, at the end),
        rollouts.npz, figures and gp.pt into ``out_dir``. ``meta`` is added to metrics.json."""
        start = time.perf_counter()
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        gp_report, bound_map, artifacts = (
            self._gp_report(out_dir) if self.needs_gp else (None, None, None)
        )
        margin = prepare_margin(self.setup)  # kind=bound: the margin, before any rollout
        rollouts = run_controllers(self.setup, self.controllers)
        o = self.output
        metrics = write_results(
            self.setup,
            rollouts,
            out_dir,
            self.meta,
            gp_report,
            o.save_arrays,
            o.figures,
            tuple(o.formats),
            o.plot_runs,
            specs=self.controllers,
            bound_map=bound_map,
            animation=o.animation,
            array_dtype=o.array_dtype,
        )
        plant = plant_record(self.setup, rollouts)  # another simulator's plant (sim.mujoco_plant)
        if plant is not None:
            metrics["plant"] = plant
        metrics["sampled_data_margin"] = margin_report(self.setup, margin)
        metrics["timings_s"]["total"] = time.perf_counter() - start
        rss = peak_rss_gib()
        metrics["peak_rss_gib"] = None if math.isnan(rss) else rss  # NaN: not measurable here
        metrics.update(meta or {})
        if artifacts is not None:
            metrics["artifacts"] = artifacts
        metrics["complete"] = True  # written last: report and skip_finished require it
        atomic_write_json(out_dir / "metrics.json", metrics)
        return Results(metrics, rollouts, out_dir, list(metrics.get("figures", [])))

    def _gp_report(self, out_dir: Path) -> tuple[dict, dict | None, dict]:
        """Train the GP, check its quality and health (before any rollout), save gp.pt; returns
        (gp report, ratio map or None, metrics.json ``artifacts``: the SHA-256 of gp.pt's bytes
        and of the training data, which ptsf_torch.app.runs.load_run checks)."""
        learned = self.learn()
        start = time.perf_counter()
        q = self.quality
        with phase("GP: error bound checked (held-out and uniform points)"):
            report = self._quality(learned)
        bound_map = report.pop("uniform_map", None)
        self.setup.timings["bound_check"] = time.perf_counter() - start
        report["fit_losses"] = learned.losses
        if getattr(learned.gp, "cache_info", None) is not None:
            report["cache"] = learned.gp.cache_info
        fitted = learned.fitted or bool(learned.losses)
        report["health"] = gp_health(
            learned.gp,
            report,
            learned.losses,
            fitted=fitted,
            pointwise_pairs=learned.gp.runs * q.test_points,
        )
        enforce(report["health"], on_failure=q.on_failure)
        learned.gp.save(out_dir / "gp.pt")
        artifacts = {
            "gp.pt": {"sha256": file_sha256(out_dir / "gp.pt")},
            "training_data": {"sha256": learned.gp.data.sha256()},
        }
        return report, bound_map, artifacts

    def _quality(self, learned: LearnedGP) -> dict:
        """gp_quality of the learned GP and bound with this study's quality options."""
        q = self.quality
        return gp_quality(
            learned.gp,
            learned.bound,
            self.setup.d_true,
            self.setup.input_map,
            q.test_points,
            seeded(q.seed, 5),
            check_resolution=q.check_resolution,
            check_points=q.check_points,
            check_seed=q.seed,
            keep_map=bool(self.output.figures or self.output.save_arrays),
            workers=worker_count(self.setup.workers, learned.gp.runs, device=self.setup.x0.device),
            certify=q.certify,
        )
