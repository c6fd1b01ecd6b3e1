"""Bench item "GP at scale": marginal-likelihood fit time vs N on a grid (Kronecker algebra, with
the dense GPyTorch path beside it where it is affordable), the sparse GP (gp.model=sgpr) on
scattered 14-D data, and the posterior cost of one control step vs N.

Long (minutes on the 2-core machine), so off by default: ``python -m ptsf_torch.bench
bench.gp_scale.enabled=true`` adds it to the bench, ``python -m ptsf_torch.app.bench_gp_scale``
runs it alone and prints JSON (``--quick``: tiny sizes, numbers meaningless).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch

from ptsf_torch.learning.data import TrainingData, grid_points
from ptsf_torch.learning.gp import MultiOutputGP
from ptsf_torch.learning.sparse import SparseGP

__all__ = ["gp_scale_item", "DEFAULTS"]

#: sizes of the full item (``quick`` shrinks them)
DEFAULTS = {
    "grid_sizes": [900, 2500, 10000],
    "dense_sizes": [900, 2500],
    "fit_iterations": 100,
    "dense_iterations": 3,
    "sparse_sizes": [10000, 50000],
    "inducing_points": 128,
    "fit_points": 2000,
    "sparse_iterations": 100,
    "query_repeats": 20,
}
_F64 = torch.float64


def _grid_data(n: int, runs: int = 1) -> TrainingData:
    box = torch.tensor([[-2 * math.pi, 2 * math.pi]] * 2, dtype=_F64)
    X = grid_points(box, n).unsqueeze(0)
    g = torch.Generator().manual_seed(0)
    d = torch.stack([5 * X[..., 0].sin() + 3 * X[..., 1].cos() + 30, 3 * X[..., 0].cos()], -1)
    y = d.expand(runs, -1, -1) + 0.01 * torch.randn(runs, n, 2, generator=g, dtype=_F64)
    return TrainingData(X, y, torch.full((2,), 0.01, dtype=_F64), box)


def _scattered_data(n: int, d_in: int = 14, m: int = 7, runs: int = 1) -> TrainingData:
    g = torch.Generator().manual_seed(0)
    box = torch.tensor([[-2.0, 2.0]] * d_in, dtype=_F64)
    X = -2 + 4 * torch.rand(runs, n, d_in, generator=g, dtype=_F64)
    d = torch.stack([X[..., j % d_in].sin() + 0.3 * X[..., (j + 7) % d_in] for j in range(m)], -1)
    y = d + 0.05 * torch.randn(runs, n, m, generator=g, dtype=_F64)
    return TrainingData(X, y, torch.full((m,), 0.05, dtype=_F64), box)


def _query_cost(gp, repeats: int) -> dict:
    """Seconds per posterior call (mean and variance, and mean only) of one query per run."""
    x = torch.zeros(gp.runs, 1, gp.input_dim, dtype=_F64)
    out = {}
    with torch.no_grad():
        gp.posterior(x)  # builds the cache
        for name, var in (("mean_and_variance_s", True), ("mean_s", False)):
            start = time.perf_counter()
            for _ in range(repeats):
                gp.posterior(x, return_var=var)
            out[name] = (time.perf_counter() - start) / repeats
    return out


def _fit_row(gp, iterations: int, path: str, repeats: int) -> dict:
    start = time.perf_counter()
    losses = gp.fit(iterations, 0.05, progress=False)
    fit_s = time.perf_counter() - start
    return {
        "num_points": gp.data.num_points,
        "path": path,
        "iterations": iterations,
        "fit_s": fit_s,
        "per_iteration_s": fit_s / max(iterations, 1),
        "final_loss": losses[-1] if losses else None,
        "posterior_step": _query_cost(gp, repeats),
    }


def gp_scale_item(opts: dict | None = None, quick: bool = False) -> dict:
    """The item's rows (module docstring); ``opts`` overrides :data:`DEFAULTS`."""
    o = {**DEFAULTS, **(opts or {})}
    if quick:
        o.update(
            grid_sizes=[100],
            dense_sizes=[100],
            fit_iterations=3,
            dense_iterations=1,
            sparse_sizes=[500],
            inducing_points=32,
            fit_points=200,
            sparse_iterations=2,
            query_repeats=2,
        )
    reps = int(o["query_repeats"])
    kron = []
    for n in o["grid_sizes"]:
        gp = MultiOutputGP(_grid_data(n), ard=True, learn_noise=True)
        assert gp.ml_grid_axes() is not None
        kron.append(_fit_row(gp, int(o["fit_iterations"]), "kronecker", reps))
    dense = []
    for n in o["dense_sizes"]:
        gp = MultiOutputGP(_grid_data(n), ard=True, learn_noise=True, structure="dense")
        dense.append(_fit_row(gp, int(o["dense_iterations"]), "dense (GPyTorch)", reps))
    sparse = []
    for n in o["sparse_sizes"]:
        start = time.perf_counter()
        gp = SparseGP(
            _scattered_data(n),
            ard=True,
            lengthscale=1.5,
            prior_mean="constant",
            inducing_points=int(o["inducing_points"]),
            fit_points=o["fit_points"],
            learn_noise=True,
        )
        row = {
            "num_points": n,
            "input_dim": 14,
            "outputs": 7,
            "inducing_points": gp.num_inducing,
            "fit_points": o["fit_points"],
            "build_s": time.perf_counter() - start,
        }
        iterations = int(o["sparse_iterations"])
        start = time.perf_counter()
        losses = gp.fit(iterations, 0.05, progress=False) if iterations > 0 else []
        row.update(iterations=iterations, fit_s=time.perf_counter() - start)
        row["per_iteration_s"] = row["fit_s"] / max(iterations, 1)
        row["final_loss"] = losses[-1] if losses else None
        start = time.perf_counter()
        with torch.no_grad():
            gp.posterior_cache()
        row["posterior_cache_s"] = time.perf_counter() - start
        row["total_s"] = row["build_s"] + row["fit_s"] + row["posterior_cache_s"]
        row["posterior_step"] = _query_cost(gp, reps)
        sparse.append(row)
    return {
        "threads": torch.get_num_threads(),
        "kronecker_fit": kron,
        "dense_fit": dense,
        "sgpr": sparse,
        "note": "posterior_step: one query per run, all outputs; exact dense O(N) mean and "
        "O(N^2) variance, Kronecker O(sum n_i^2), SGPR O(M) mean and O(M^2) variance per output",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(json.dumps(gp_scale_item(quick=args.quick), indent=1))


if __name__ == "__main__":
    main()
