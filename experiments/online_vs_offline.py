"""Offline vs online GP learning when the offline data miss the region the robot visits.

The paper's two-link experiment (conf/experiment/two_link.yaml), but the 900 offline
measurements lie on a 30 x 30 grid over q1 in [-2 pi, -0.5], q2 in [-2 pi, 2 pi]: no data where the
arm starts (q1 ~ 2.8..3.8) or where the safe set is (0 <= q1 <= pi/2). The error bound (Lemma 1)
is taken over the paper's whole domain [-2 pi, 2 pi]^2, so it is valid along the trajectories;
there the offline posterior std is the prior's and eta is large.

Controllers (same runs, same x0 and per-run d):
- ptsc: no model of d (Abel et al.);
- ptsgpc_offline: the GP of the sub-box data;
- ptsgpc_online: the same GP, learning online (learning/online.py: midpoint acceleration
  residual + data noise every `--every` steps where the posterior std exceeds `--min-std`, at
  most `--budget` points per run, block-Cholesky appends);
- ptsgpc_paper (with --paper): the paper's GP (data on the whole domain), for reference.

Usage:  OMP_NUM_THREADS=1 python experiments/online_vs_offline.py --runs 10 --out /tmp/online
Writes summary.json (PTSf rates, eta statistics along the trajectories, online data counts).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup
from ptsf_torch.app.config import config_dir
from ptsf_torch.control.controllers import GPModel, ZeroModel
from ptsf_torch.core.seeding import seeded
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.learning import ErrorBound, MultiOutputGP, TrainingData, make_dataset
from ptsf_torch.learning.coverage import uniform_check
from ptsf_torch.learning.online import OnlineGPModel
from ptsf_torch.sim.metrics import rollout_summary
from ptsf_torch.sim.rollout import rollout

DOMAIN = [[-2 * math.pi, 2 * math.pi]] * 2
DATA_BOX = [[-2 * math.pi, -0.5], [-2 * math.pi, 2 * math.pi]]


def _gp(setup, cfg, box, seed_stream):
    data = make_dataset(
        setup.d_true,
        cfg.runs,
        setup.input_map,
        box,
        900,
        "grid",
        cfg.data.noise_std,
        seeded(cfg.seed, seed_stream),
    )
    # the bound's domain is the whole [-2 pi, 2 pi]^2, whatever the data cover
    data = TrainingData(
        data.inputs, data.targets, data.noise_std, torch.tensor(DOMAIN, dtype=torch.float64)
    )
    mean = cfg.gp.mean  # the configured prior mean (default: constant, marginal likelihood)
    gp = MultiOutputGP(
        data,
        kernel="rbf",
        lengthscale=0.4,
        signal_std=1.0,
        prior_mean=mean.kind,
        mean_estimate=mean.estimate,
        mean_value=None if mean.value is None else list(mean.value),
    )
    bound = ErrorBound.from_gp(
        gp, cfg.bound.delta, cfg.bound.tau, cfg.bound.safety_factor, generator=seeded(cfg.seed, 4)
    )
    return gp, bound


def _eta_stats(eta: torch.Tensor, t: torch.Tensor, windows) -> dict:
    """eta ``(R, T, m)`` along the trajectories: per window the median and max over runs and
    times (per joint), and the median at the last step."""
    out = {}
    tt = t[:-1]
    for k, (t0, T) in enumerate(windows):
        sel = (tt >= t0) & (tt < t0 + T)
        if not bool(sel.any()):
            continue
        e = eta[:, sel]
        out[f"w{k + 1}"] = {
            "median": e.flatten(0, 1).median(0).values.tolist(),
            "mean": e.mean((0, 1)).tolist(),
            "max": e.amax((0, 1)).tolist(),
        }
    out["final_median"] = eta[:, -1].median(0).values.tolist()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--horizon", type=float, default=3.0)
    ap.add_argument("--budget", type=int, default=200)
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--min-std", type=float, default=0.02)
    ap.add_argument("--target", default="residual", choices=["residual", "exact"])
    ap.add_argument("--paper", action="store_true", help="also run the paper's full-domain GP")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/online_vs_offline"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    overrides = [
        "+experiment=two_link",
        f"runs={args.runs}",
        f"sim.horizon={args.horizon}",
        f"seed={args.seed}",
        "progress=false",
    ]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    setup, _ = build_setup(cfg)
    gp, bound = _gp(setup, cfg, DATA_BOX, 3)
    models = {
        "ptsc": ZeroModel(),
        "ptsgpc_offline": GPModel(gp, bound, setup.input_map),
        "ptsgpc_online": OnlineGPModel(
            gp,
            bound,
            setup.input_map,
            setup.system,
            budget=args.budget,
            every=args.every,
            min_std=args.min_std,
            target=args.target,
            d_true=setup.d_true,
            seed=args.seed,
        ),
    }
    if args.paper:
        gp_p, bound_p = _gp(setup, cfg, DOMAIN, 3)
        models["ptsgpc_paper"] = GPModel(gp_p, bound_p, setup.input_map)
    plant = Plant(setup.system, setup.d_true)
    m = setup.system.block_dim
    summary = {"args": {k: str(v) for k, v in vars(args).items()}, "data_box": DATA_BOX}
    summary["bound"] = {"beta": bound.beta, "gamma_mean": bound.gamma.mean(0).tolist()}
    # Lemma 1 per run and for all x of the domain (learning.coverage), for the offline GP
    check = uniform_check(gp, bound, setup.d_true, setup.input_map, resolution=101)
    summary["bound"]["uniform_coverage"] = check["coverage"]
    summary["bound"]["worst_ratio"] = check["worst"]
    for name, model in models.items():
        ctrl = setup.filter(model)  # the study's chain (with its kappa), QP, margin
        start = time.perf_counter()
        ro = rollout(plant, ctrl, setup.x0, setup.horizon, setup.dt, setup.method)
        elapsed = time.perf_counter() - start
        with torch.no_grad():
            h = setup.barrier(ro.x[..., :m])
        q_ref = setup.reference.derivative(ro.t)
        s = rollout_summary(ro, h, q_ref, m, setup.schedule, setup.tol)
        row = {
            "ptsf_rate": s["ptsf_rate"],
            "ptsf_rate_strict": s["ptsf_rate_strict"],
            "ptsf_rate_certified": s["ptsf_rate_certified"],
            "min_h": s["min_h"],
            "qp_infeasible_steps": s["qp_infeasible_steps"],
            "qp_infeasible_runs": s["qp_infeasible_runs"],
            "max_abs_u": s["max_abs_u"],
            "tracking_rmse": s["tracking_rmse"],
            "eta": _eta_stats(ro.info["eta"], ro.t, setup.schedule.windows),
            "rollout_s": elapsed,
        }
        steps = ro.info["infeasible"].any(0).nonzero().flatten()
        row["infeasible_times"] = sorted({round(float(ro.t[k]), 3) for k in steps.tolist()})
        if isinstance(model, OnlineGPModel):
            row["online_points_per_run"] = model.online.count.tolist()
            row["trajectory_bound_coverage"] = model.trajectory_coverage
        elif isinstance(model, GPModel):  # |d - mu| <= eta along the trajectory (mean re-evaluated)
            with torch.no_grad():
                mu, _ = model.gp.posterior(setup.input_map(ro.x[:, :-1]), return_var=False)
                err = (setup.d_true(ro.x[:, :-1]) - mu).abs()
            row["trajectory_bound_coverage"] = float(
                (err <= ro.info["eta"]).all(-1).double().mean()
            )
        summary[name] = row
        print(
            f"{name:15s} PTSf {['n/a' if r is None else round(r, 2) for r in s['ptsf_rate']]} "
            f"min h {min(s['min_h']):.3g} infeasible steps {s['qp_infeasible_steps']} "
            f"eta median w1/w2 {[round(v, 3) for v in row['eta'].get('w1', {}).get('median', [])]}"
            f"/{[round(v, 3) for v in row['eta'].get('w2', {}).get('median', [])]} "
            f"coverage {row.get('trajectory_bound_coverage')} "
            f"({elapsed:.0f} s)"
            + (
                f" online points {row['online_points_per_run']}"
                if "online_points_per_run" in row
                else ""
            )
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"written: {args.out / 'summary.json'}")


if __name__ == "__main__":
    main()
