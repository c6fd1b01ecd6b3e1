"""Numerical constants of ptsf_torch, in one place, each with the reason for its value.

Nothing else in the package hard-codes a tolerance, jitter or cap; configs may override the ones
that are user-facing (they are the defaults of the corresponding constructor arguments).
"""

from __future__ import annotations

import torch

__all__ = [
    "DEFAULT_DTYPE",
    "GP_JITTER",
    "GP_NOISE_LOWER_BOUND",
    "GP_MAX_CHOLESKY_SIZE",
    "QP_SLACK_WEIGHT",
    "QP_ACTIVE_TOL",
    "QP_FEASIBILITY_TOL",
    "QP_MULTIPLIER_TOL",
    "QP_ENUMERATE_SINGULAR_TOL",
    "QP_ENUMERATE_MAX_SETS",
    "PHI_RATE_KAPPA",
    "PHI_ABSOLUTE_CAP",
    "GAIN_MARGIN",
    "GAIN_FLOOR",
    "GAIN_CEILING",
    "BARRIER_TOL",
    "LIPSCHITZ_SAFETY_FACTOR",
    "LIPSCHITZ_SAMPLES",
    "COVERAGE_CHUNK",
    "DATA_CHUNK_RUNS",
    "FARKAS_TOL",
    "GAIN_FEASIBILITY_MARGIN",
]

#: GP, bound, barrier chain and QP math run in float64: the Gram matrix of 900 points with
#: noise variance 1e-4 has condition numbers near 1e6..1e8, too many for float32.
DEFAULT_DTYPE = torch.float64

#: the QP (SafetyQP) and the error bound (ErrorBound) refuse other dtypes. Measured on the paper
#: experiment with dtype=float32, runs=10: 23-24k of 30k steps infeasible for every filtered
#: controller (float64: 0-36), 4.7x slower; the dense GP path gave eta up to 25% too small near
#: training points.
FLOAT64_ONLY = (
    "torch.float64 (float32 breaks the QP and the GP error bound: 23-24k of 30k steps "
    "infeasible per filtered controller, eta up to 25% too small near training points)"
)

#: Added to the Gram matrix diagonal on top of the noise variance before the Cholesky
#: factorisation; small against the smallest noise variance we allow (1e-8) so the posterior is
#: unchanged to ~1e-10 relative, large enough to absorb round-off asymmetry.
GP_JITTER = 1e-10

#: Lower bound of the learnable GP noise *variance*. GPyTorch's default GreaterThan(1e-4) would
#: pin the paper's noise std 0.01 (variance 1e-4) to the constraint boundary.
GP_NOISE_LOWER_BOUND = 1e-8

#: GPyTorch switches from Cholesky to CG/Lanczos above ``max_cholesky_size`` (default 800), which
#: gave predictive variances off by up to ~400x at N = 900. Every GPyTorch call in ptsf_torch runs
#: under this setting, large enough that exact Cholesky is always used.
GP_MAX_CHOLESKY_SIZE = 1_000_000

#: Weight rho of the quadratic slack penalty rho * ||s||^2 in the QP. The slack is only used when
#: the hard problem is infeasible (see safety.filter); rho trades violation against distance to
#: u_nom in that case: 1e6 makes violation 1e6 times more expensive than deviation.
QP_SLACK_WEIGHT = 1e6

#: A (row-normalised) constraint with residual below this is treated as active when polishing
#: the solver's answer on the exact KKT system.
QP_ACTIVE_TOL = 1e-5

#: Residual (row-normalised, in input units) below which a constraint counts as satisfied; larger
#: violations of the hard problem mark the step infeasible.
QP_FEASIBILITY_TOL = 1e-7

#: Lagrange multipliers above -this are accepted as non-negative in the KKT check of the polish.
QP_MULTIPLIER_TOL = 1e-9

#: The enumerated QP (safety.qp_enumerate) skips a candidate active set whose Gram matrix has a
#: pivot ratio (sin^2 of the angle between a unit row and the span of the others) below this:
#: angles below 1e-5 rad. Such a set solves a (near) rank-deficient KKT system whose multipliers
#: are unbounded; by Caratheodory an independent subset carries the same optimum.
QP_ENUMERATE_SINGULAR_TOL = 1e-10

#: SafetyQP(method="auto") enumerates (exact, no solver) while the hard plus relaxed candidate
#: count stays below this; above it the solver path is used. 4 barrier rows, 2 inputs, both
#: bounds: 37 + 144 = 181 candidates; 1024 keeps the (B, C, m, m) candidate tensors small.
QP_ENUMERATE_MAX_SETS = 1024

#: The sampled (zero-order hold) loop diverges when a barrier rate c * phi(t) exceeds ~1/dt. The
#: blow-up is frozen once c * phi >= kappa / dt or c * dphi >= (kappa / dt)^2; kappa = 0.5 kept the
#: paper's loop stable at dt = 1 ms (ecosystem notes). It is not a change "close to T_pre" only:
#: in the paper's window 2 (T_pre = 3 s) phi is frozen from s = 1.12 s on with c = 1, earlier for
#: larger gains (safety.blowup, README).
PHI_RATE_KAPPA = 0.5

#: The absolute cap of the authors' prototype: phi and dphi clipped at 6000 (safety.blowup.PhiCap).
PHI_ABSOLUTE_CAP = 6000.0

#: Theorem 1 needs c_i > max{0, -dh_i(t0)/h_i(t0)}; the gain is chosen as
#: max(floor, (1 + margin) * that bound + margin), with a strict margin so ">" holds.
GAIN_MARGIN = 0.1
GAIN_FLOOR = 1.0
#: Gains are capped: -dh/h is unbounded as h(t0) -> 0. A capped gain is recorded.
GAIN_CEILING = (
    None  # None: kappa / dt (a larger c makes c * phi(t0) exceed the sampled-loop rate cap)
)

#: Barrier values above -BARRIER_TOL count as safe in the PTSf metrics (the integrator and the
#: sampled control make exact h >= 0 unattainable at the boundary).
BARRIER_TOL = 1e-3

#: L_d (Lipschitz constant of the unknown d) is estimated from the posterior mean gradient on
#: LIPSCHITZ_SAMPLES points of the input box, times this safety factor (Lederer et al. 2019
#: approximate it from data; a factor > 1 guards against under-sampling).
LIPSCHITZ_SAFETY_FACTOR = 2.0
LIPSCHITZ_SAMPLES = 1024

#: Check points per posterior call of the uniform bound check (learning.coverage): bounds the
#: (R, chunk, N) kernel rows of the dense posterior path to ~0.3 GB for R = 100, N = 900, m = 1.
COVERAGE_CHUNK = 512

#: Runs per evaluation of the true d when the training data are made (learning.data): d's
#: intermediates stay those of 250 runs (~4 MB per (R, N, m) buffer at N = 900, m = 2), so a
#: 10000-run study holds one (R, N, m) target buffer, not three.
DATA_CHUNK_RUNS = 250

#: A Farkas vector y (sum y = 1, normalised rows) proves infeasibility when b^T y exceeds this:
#: far above HiGHS's ~1e-9 feasibility tolerance, far below any margin that matters (input units).
FARKAS_TOL = 1e-7

#: Margin rho (input units per normalised row, e.g. Nm) the feasibility-aware gain policy leaves in
#: the tightened QP at a window start, so that it stays feasible over the first steps while the
#: state and phi move (safety.feasibility). 0 asks for bare feasibility at t0 only.
GAIN_FEASIBILITY_MARGIN = 1.0
