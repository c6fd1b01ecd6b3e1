"""Batched exact GPs for the unknown dynamics: one GP per output component d_j and per Monte
Carlo run, as a single GPyTorch model with ``batch_shape = (R, m)``.

Posterior (paper eqs. 3-4), per run and output j, with K_j the Gram matrix of the N training
inputs X, sigma_n^2 the noise variance, y_j the targets and m_j the prior mean (zero in the
paper; constant or a user function, see learning.means):

    mu_j(x)      = m_j(x) + k_j(x)^T (K_j + sigma_n^2 I)^-1 (y_j - m_j(X))     (3)
    sigma_j^2(x) = k_j(x, x) - k_j(x)^T (K_j + sigma_n^2 I)^-1 k_j(x)            (4)

GPyTorch does the modelling and the marginal-likelihood fit; the control loop evaluates (3)-(4)
with an explicit Cholesky factorisation (never GPyTorch's CG/Lanczos path, see settings) cached
per hyperparameter state:

- ``variance_mode="exact"``: v = L^-1 k(x) by a triangular solve per call;
- ``variance_mode="cached"``: the dense inverse factor W = L^-1 is precomputed once and v = W k(x)
  is one matrix product (same math, faster for many queries; agreement tested);
- runs/outputs whose inputs and hyperparameters coincide share one factorisation (the paper's
  fixed hyperparameters on a shared grid need one 900 x 900 Cholesky for all runs);
- on a full grid with the rbf kernel and shared hyperparameters the posterior is evaluated by
  exact Kronecker algebra (learning.kronecker), O(N) instead of O(N^2) per query.

The cache is keyed by the version counters and the values of the hyperparameters and by whether
autograd is on, so it never goes stale after an optimiser step or a GPyTorch setter and carries
gradients when fine-tuning.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path

import gpytorch
import torch

import ptsf_torch.learning.kronecker_mll as kronecker_mll
from ptsf_torch.core.checks import check_finite, check_positive
from ptsf_torch.core.exceptions import ConfigError, ShapeError, ValueRangeError, expected
from ptsf_torch.core.progress import progress as progress_bar
from ptsf_torch.core.settings import GP_JITTER, GP_MAX_CHOLESKY_SIZE, GP_NOISE_LOWER_BOUND
from ptsf_torch.learning.data import TrainingData
from ptsf_torch.learning.kernels import (
    check_kernel,
    kernel_from_sqdist,
    kernel_matrix,
    kernel_of_scaled,
    make_gpytorch_kernel,
)
from ptsf_torch.learning.kronecker import BatchedKroneckerPosterior, KroneckerPosterior, grid_axes
from ptsf_torch.learning.means import PriorMean

__all__ = ["MultiOutputGP"]

_FORMAT = "ptsf_torch.gp/2"
#: checkpoints of ptsf_torch 0.1 (zero prior mean, no mean parameter): still loaded
_FORMAT_V1 = "ptsf_torch.gp/1"
#: the training data's entries of a saved state (tensors)
_STATE_TENSORS = ("inputs", "targets", "noise_std", "box")


class _BatchExactGP(gpytorch.models.ExactGP):
    def __init__(self, train_x, train_y, likelihood, kernel, mean):
        super().__init__(train_x, train_y, likelihood)
        self.mean_module = mean
        self.covar_module = kernel

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _same_values(a: tuple, b: tuple) -> bool:
    return len(a) == len(b) and all(
        x.shape == y.shape and x.device == y.device and torch.equal(x, y) for x, y in zip(a, b)
    )


#: Queries per call of the folded variance products of MultiOutputGP.posterior (shared
#: factor). MKL's GEMM / TRSM give one query (row / column) a result that depends on how many
#: are passed together (size-dependent kernels), which made chunked simulation
#: (sim.batch_size) differ from one batch at ~1e-16 relative; with every call on exactly this
#: many queries a query's result was measured independent of its position in the block and of
#: the other queries (TRSM and row-major GEMM up to 64 queries; column-major W @ B only up to 8).
_QUERY_BLOCK = 32


def _query_blocks(op, rows: torch.Tensor) -> torch.Tensor:
    """``op`` (maps ``(..., P, N)`` query blocks to ``(..., P)``, each query on its own) applied
    to ``rows (..., C, N)`` in blocks of exactly _QUERY_BLOCK queries (the last one
    zero-padded); returns ``(..., C)``."""
    C = rows.shape[-2]
    pad = (-C) % _QUERY_BLOCK
    if pad:
        rows = torch.cat([rows, rows.new_zeros(*rows.shape[:-2], pad, rows.shape[-1])], dim=-2)
    out = [op(rows[..., j : j + _QUERY_BLOCK, :]) for j in range(0, C + pad, _QUERY_BLOCK)]
    return torch.cat(out, dim=-1)[..., :C]


#: kernel-row elements (runs x outputs x queries x training points) per block of runs of the
#: dense posterior with one factor per run: the (R, m, Q, N) rows of the uniform check (100 runs
#: x 7 outputs x 512 points x 200 for the panda: 0.57 GB per temporary, written to fresh pages)
#: stay ~16 MB, cache-sized (2.8x faster there); each run's operations are unchanged (the
#: products and triangular solves are batched over runs, one problem per run), but a BLAS may
#: pick another kernel for another batch size: blocks agree with one batch to round-off, and bit
#: for bit only where the BLAS does not (docs/reproducibility.md)
POSTERIOR_BLOCK_ELEMENTS = 2**21

#: largest cached scaled training-input tensor X / l ``(R, mk, N, d)`` (elements; 64 MB)
SCALED_INPUTS_MAX_ELEMENTS = 2**23


def _runs_per_block(c: dict, R: int, Q: int) -> int:
    """Runs per block of the dense posterior for ``Q`` queries per run: all ``R`` unless the
    cache has one factor per run (``L (R, mk, N, N)``) and the kernel rows exceed
    POSTERIOR_BLOCK_ELEMENTS."""
    L = c["L"]
    if c["shared"] or R == 1 or L.shape[0] != R:
        return R
    per_run = L.shape[1] * max(Q, 1) * L.shape[-1]
    return max(1, min(R, POSTERIOR_BLOCK_ELEMENTS // per_run))


def cache_of_runs(c: dict, R: int, index: slice) -> dict:
    """The dense posterior cache ``c`` of the runs ``index``: entries with a leading run
    dimension ``R`` sliced (views), shared ones (leading 1) and flags as they are."""
    return {
        k: v[index] if isinstance(v, torch.Tensor) and v.ndim and v.shape[0] == R else v
        for k, v in c.items()
    }


def _check_arguments(
    kernel, structure, variance_mode, lengthscale, signal_std, noise_std, rq_alpha
) -> torch.Tensor:
    """The lengthscale as a float64 tensor, once kernel, modes and hyperparameters are checked."""
    check_kernel(kernel)
    if structure not in ("auto", "dense"):
        raise ConfigError(expected("structure", "'auto' or 'dense'", structure))
    if variance_mode not in ("exact", "cached"):
        raise ConfigError(expected("variance_mode", "'exact' or 'cached'", variance_mode))
    ls = check_positive("lengthscale", lengthscale, elementwise=True)
    check_positive("signal_std", signal_std, elementwise=True)
    check_positive("noise_std", noise_std, elementwise=True, allow_none=True)
    check_positive("rq_alpha", rq_alpha, elementwise=True)
    return ls


def _check_mean_function(state: dict, mean_function) -> None:
    """Raise a ConfigError unless mean_function is given exactly when the saved model had one."""
    if state.get("has_mean_function", False) != (mean_function is not None):
        raise ConfigError(
            expected(
                "mean_function",
                "the prior mean function the model was saved with"
                if state.get("has_mean_function", False)
                else "None (the model was saved without a prior mean function)",
                mean_function,
            )
        )


class MultiOutputGP(torch.nn.Module):
    """m independent exact GPs for each of R runs, trained and evaluated as one batched model.

    Args:
        data: training set (inputs ``(1 or R, N, d_in)``, targets ``(R, N, m)``).
        kernel: one of ``rbf``, ``matern32``, ``matern52``, ``rq``.
        lengthscale: initial/fixed lengthscale, a scalar or ``d_in`` values (ARD).
        signal_std: sigma_f (outputscale = sigma_f^2).
        noise_std: GP noise std; ``None`` uses the data's known noise std per output.
        ard: one lengthscale per input dimension.
        learn_noise: optimise the noise in :meth:`fit` (else fixed).
        rq_alpha: shape parameter of the rq kernel.
        variance_mode: ``"exact"`` or ``"cached"`` (see module docstring).
        structure: ``"auto"`` uses the exact Kronecker posterior (learning.kronecker) for rbf
            kernels on shared full grids outside autograd; ``"dense"`` always uses Cholesky.
        prior_mean: ``"zero"`` (the paper), ``"constant"`` or ``"function"`` (learning.means).
        mean_estimate: for a constant mean, ``"ml"`` (marginal likelihood), ``"data_mean"`` or
            ``"fixed"`` (then ``mean_value``, one number or one per output).
        mean_function: for ``prior_mean="function"``, a callable ``(R, ..., d_in) ->
            (R, ..., m)`` of the GP input.
    """

    #: the ``gp.model`` name of this class (learning.sparse.GP_MODELS), saved in :meth:`state`
    gp_model = "exact"

    def __init__(
        self,
        data: TrainingData,
        kernel: str = "rbf",
        lengthscale: float | Sequence[float] = 0.4,
        signal_std: float = 1.0,
        noise_std: float | Sequence[float] | None = None,
        ard: bool = False,
        learn_noise: bool = False,
        rq_alpha: float = 1.0,
        variance_mode: str = "exact",
        structure: str = "auto",
        *,
        prior_mean: str = "zero",
        mean_estimate: str = "ml",
        mean_value: float | Sequence[float] | None = None,
        mean_function=None,
        _estimate_mean: bool = True,
    ) -> None:
        super().__init__()
        ls = _check_arguments(
            kernel, structure, variance_mode, lengthscale, signal_std, noise_std, rq_alpha
        )
        self.structure = structure
        self.data = data
        self.kernel_name = kernel
        self.ard = bool(ard)
        self.learn_noise = bool(learn_noise)
        self.variance_mode = variance_mode
        R, _, m = data.targets.shape
        d = data.inputs.shape[-1]
        self.runs, self.num_outputs, self.input_dim = R, m, d
        if ls.numel() not in (1, d) or (ls.numel() == d and d > 1 and not ard):
            raise ShapeError(
                expected("lengthscale", f"a scalar or {d} values with ard=true", lengthscale)
            )
        self.model = self._batched_exact_gp(prior_mean, mean_estimate, mean_value, mean_function)
        self.likelihood = self.model.likelihood
        self._initialise_hyperparameters(ls, signal_std, noise_std, rq_alpha)
        self.likelihood.raw_noise.requires_grad_(self.learn_noise)
        self._cache = None
        self._cache_key = None
        self._override: dict[str, torch.Tensor] = {}
        self._override_version = 0
        #: every run is the same GP (:meth:`repeat_runs`): a check of one run holds for all
        self.repeated_runs = False
        self._gpytorch_values = None
        #: False for a subset() of a model that did not share one factorisation: the subset
        #: then keeps the per-run code path (same arithmetic per run as its parent)
        self._allow_shared = True
        #: posterior std (1^T A^-1 1)^(-1/2) ``(R, m)`` of an ``ml`` constant mean (else None)
        self.prior_mean_std: torch.Tensor | None = None
        if _estimate_mean:
            self.estimate_prior_mean()

    def _batched_exact_gp(
        self, prior_mean, mean_estimate, mean_value, mean_function
    ) -> _BatchExactGP:
        """The GPyTorch model, batch_shape (R, m): likelihood, kernel and prior mean m_j."""
        data, (R, m, d) = self.data, (self.runs, self.num_outputs, self.input_dim)
        dtype, device = data.targets.dtype, data.targets.device
        batch = torch.Size([R, m])
        train_x = data.inputs.unsqueeze(1).expand(R, m, data.targets.shape[1], d)
        train_y = data.targets.permute(0, 2, 1)  # a view: fit() makes it contiguous per step
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            batch_shape=batch,
            noise_constraint=gpytorch.constraints.GreaterThan(GP_NOISE_LOWER_BOUND),
        )
        covar = make_gpytorch_kernel(self.kernel_name, batch, d if self.ard else None)
        mean = PriorMean(
            prior_mean,
            batch,
            estimate=mean_estimate,
            value=mean_value,
            function=mean_function,
            dtype=dtype,
            device=device,
        )
        return _BatchExactGP(train_x, train_y, likelihood, covar, mean).to(
            dtype=dtype, device=device
        )

    def _initialise_hyperparameters(self, ls, signal_std, noise_std, rq_alpha) -> None:
        """Write the initial lengthscale, sigma_f^2, sigma_n^2 and rq alpha into the model."""
        data, (R, m) = self.data, (self.runs, self.num_outputs)
        dtype, device = data.targets.dtype, data.targets.device
        with torch.no_grad():
            base = self.model.covar_module.base_kernel
            base.lengthscale = ls.to(dtype=dtype, device=device).expand(*base.lengthscale.shape)
            self.model.covar_module.outputscale = torch.full(
                (R, m), float(signal_std) ** 2, dtype=dtype, device=device
            )
            noise = (
                data.noise_std
                if noise_std is None
                else torch.as_tensor(noise_std, dtype=dtype, device=device)
            )
            noise_var = (noise.to(dtype=dtype, device=device) ** 2).clamp_min(
                GP_NOISE_LOWER_BOUND * 1.001
            )
            self.likelihood.noise = noise_var.expand(m).expand(R, m).unsqueeze(-1).clone()
            if self.kernel_name == "rq":
                base.alpha = torch.full_like(base.alpha, float(rq_alpha))

    # ----------------------------------------------------------------------------- parameters
    @property
    def lengthscale(self) -> torch.Tensor:
        """``(R, m, 1, d or 1)``."""
        if "lengthscale" in self._override:
            return self._override["lengthscale"]
        return self.model.covar_module.base_kernel.lengthscale

    @property
    def outputscale(self) -> torch.Tensor:
        """sigma_f^2 ``(R, m)``."""
        if "outputscale" in self._override:
            return self._override["outputscale"]
        return self.model.covar_module.outputscale

    @property
    def noise(self) -> torch.Tensor:
        """Noise variance ``(R, m)``."""
        if "noise" in self._override:
            return self._override["noise"]
        return self.likelihood.noise.squeeze(-1)

    def set_hyperparameters(
        self,
        lengthscale: torch.Tensor | None = None,
        outputscale: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> None:
        """Differentiable override of the hyperparameters used by :meth:`posterior` (closed-loop
        fine-tuning: the tensors may carry autograd history). Shapes broadcast to
        ``(R, m, 1, d or 1)``, ``(R, m)``, ``(R, m)``; ``None`` keeps the model's value. The
        posterior cache is rebuilt. :meth:`commit_hyperparameters` writes them into the model."""
        R, m = self.runs, self.num_outputs
        shape_ls = self.model.covar_module.base_kernel.lengthscale.shape
        new = {}
        for name, value, shape in (
            ("lengthscale", lengthscale, shape_ls),
            ("outputscale", outputscale, (R, m)),
            ("noise", noise, (R, m)),
        ):
            if value is not None:
                if not bool((value.detach() > 0).all()):
                    raise ValueRangeError(
                        expected(f"{name}", "positive values", value.detach().tolist())
                    )
                new[name] = value.expand(shape)
        self._override = new
        self._override_version += 1
        self._cache = None

    def commit_hyperparameters(self) -> None:
        """Write the override values into the GPyTorch modules (detached) and clear it."""
        with torch.no_grad():
            if "lengthscale" in self._override:
                self.model.covar_module.base_kernel.lengthscale = (
                    self._override["lengthscale"].detach().clone()
                )
            if "outputscale" in self._override:
                self.model.covar_module.outputscale = self._override["outputscale"].detach().clone()
            if "noise" in self._override:
                self.likelihood.noise = self._override["noise"].detach().unsqueeze(-1).clone()
        self._override = {}
        self._override_version += 1
        self._cache = None

    @property
    def rq_alpha(self) -> torch.Tensor | None:
        return (
            self.model.covar_module.base_kernel.alpha.squeeze(-1).squeeze(-1)
            if self.kernel_name == "rq"
            else None
        )

    def hyperparameters(self) -> dict[str, list]:
        out = {
            "lengthscale": self.lengthscale.detach().squeeze(-2).cpu().tolist(),
            "signal_std": self.outputscale.detach().sqrt().cpu().tolist(),
            "noise_std": self.noise.detach().sqrt().cpu().tolist(),
        }
        if self.rq_alpha is not None:
            out["rq_alpha"] = self.rq_alpha.detach().cpu().tolist()
        return out

    # ------------------------------------------------------------------------------------ fit
    def fit(
        self,
        iterations: int = 100,
        lr: float = 0.05,
        optimizer: str = "adam",
        progress: bool = True,
    ) -> list[float]:
        """Maximise the exact marginal likelihood of every (run, output) GP jointly (the loss is
        the sum over the batch, so each GP's gradient is its own). Returns the loss per step
        (negative log marginal likelihood per data point, summed over the batch). On a shared
        full grid with the rbf kernel (:meth:`ml_grid_axes`) the loss and its gradient come
        from Kronecker algebra (learning.kronecker_mll, O(sum n_i^3 + N sum n_i) per GP and
        step), else from GPyTorch's dense Cholesky: the same values (:meth:`neg_mll`)."""
        if not (isinstance(iterations, int) and iterations >= 0):
            raise ValueRangeError(expected("iterations", "an integer >= 0", iterations))
        check_positive("lr", lr, elementwise=True)
        mean = self.model.mean_module
        mean.constant.requires_grad_(mean.learnable)
        params = [p for p in self.model.parameters() if p.requires_grad]
        if optimizer == "adam":
            opt = torch.optim.Adam(params, lr=lr)
        elif optimizer == "lbfgs":
            opt = torch.optim.LBFGS(params, lr=lr, max_iter=20, line_search_fn="strong_wolfe")
        else:
            raise ConfigError(expected("optimizer", "'adam' or 'lbfgs'", optimizer))
        self.model.train()
        losses: list[float] = []
        bar = progress_bar(
            range(iterations), desc="GP marginal likelihood", disable=not progress, leave=False
        )
        axes = self.ml_grid_axes()
        with gpytorch.settings.max_cholesky_size(GP_MAX_CHOLESKY_SIZE), self._fit_threads(axes):
            for _ in bar:

                def closure():
                    opt.zero_grad()
                    loss = self.neg_mll(axes).sum()
                    loss.backward()
                    return loss

                loss = opt.step(closure)
                losses.append(float(loss.detach()))
                bar.set_postfix(loss=f"{losses[-1]:.4g}")
        mean.constant.requires_grad_(False)
        self.model.eval()
        self._cache = None
        self.estimate_prior_mean()  # the exact maximiser over c at the fitted kernel
        return losses

    def _fit_threads(self, axes: list[torch.Tensor] | None):
        """The intra-op thread setting of :meth:`fit`: one thread on the Kronecker path (its
        matrices are n_i x n_i, kronecker_mll.one_thread), torch's setting for the dense one."""
        return kronecker_mll.one_thread() if axes is not None else contextlib.nullcontext()

    def ml_grid_axes(self) -> list[torch.Tensor] | None:
        """The grid axes when :meth:`fit` uses the exact Kronecker marginal likelihood
        (learning.kronecker_mll): ``structure="auto"``, the rbf kernel (product-separable; the
        Matern and rq kernels are not, and keep the dense Cholesky) and inputs that are one full
        grid shared by all runs (learning.kronecker.grid_axes, the posterior's detector); else
        None."""
        if self.structure != "auto" or self.kernel_name != "rbf" or not self.data.shared_inputs:
            return None
        return grid_axes(self.data.inputs[0])

    def neg_mll(self, axes: list[torch.Tensor] | None = None) -> torch.Tensor:
        """Negative log marginal likelihood per data point ``(R, m)`` of the GPyTorch model's
        hyperparameters (what :meth:`fit` minimises, summed): by Kronecker algebra on the grid
        ``axes`` (:meth:`ml_grid_axes`), else GPyTorch's ExactMarginalLogLikelihood (dense
        Cholesky). The same value either way (tested to 1e-8 relative); differentiable."""
        if axes is None:
            mll = gpytorch.mlls.ExactMarginalLogLikelihood(self.likelihood, self.model)
            with gpytorch.settings.max_cholesky_size(GP_MAX_CHOLESKY_SIZE):
                out = self.model(*self.model.train_inputs)
                return -mll(out, self.model.train_targets.contiguous())
        from ptsf_torch.learning.kronecker_mll import kronecker_neg_mll

        R, m, d = self.runs, self.num_outputs, self.input_dim
        residual = self.data.targets - self.prior_mean.values(self.data.inputs)  # (R, N, m)
        ls = self.model.covar_module.base_kernel.lengthscale.reshape(R * m, -1).expand(R * m, d)
        loss = kronecker_neg_mll(
            axes,
            residual.permute(0, 2, 1).reshape(R * m, -1),
            ls,
            self.model.covar_module.outputscale.reshape(R * m),
            self.likelihood.noise.reshape(R * m),
        )
        return loss.reshape(R, m)

    # ----------------------------------------------------------------------------- prior mean
    @property
    def prior_mean(self) -> PriorMean:
        return self.model.mean_module

    def estimate_prior_mean(self) -> None:
        """Set an estimated constant prior mean (learning.means) from the data and the current
        kernel hyperparameters: ``ml`` by its closed form c = 1^T A^-1 y / 1^T A^-1 1 (A = K +
        sigma_n^2 I, one Cholesky factor per distinct hyperparameter set), ``data_mean`` by the
        mean of the targets. Other means are left unchanged."""
        mean = self.prior_mean
        if mean.kind != "constant" or mean.estimate == "fixed":
            return
        with torch.no_grad():
            y = self.data.targets.permute(0, 2, 1)  # (R, m, N)
            if mean.estimate == "data_mean":
                mean.constant.copy_(y.mean(-1))
            else:
                num, den = self._ml_mean_terms(y)
                mean.constant.copy_(num / den)
                self.prior_mean_std = den.rsqrt().expand(self.runs, self.num_outputs).clone()
        self._cache = None

    def _ml_mean_terms(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """1^T A^-1 y and 1^T A^-1 1 of the ``ml`` constant mean for the targets ``y (R, m, N)``
        (A = K + sigma_n^2 I; a model with another A overrides this)."""
        shared = self._shared()
        ls, os_, noise, alpha = self._hyper_tensors(shared, not shared and self._runs_shared())
        a1 = self._solve_ones(shared, ls, os_, noise, alpha)  # A^-1 1, (Rk, mk, N)
        return (a1 * y).sum(-1), a1.sum(-1)  # (A symmetric), (R, m)

    # ------------------------------------------------------------------------------ posterior
    def _hyper_key(self):
        """Snapshot identifying the hyperparameter state the cache was built for. Version
        counters alone miss GPyTorch's setters (``kernel.lengthscale = ...`` writes via
        ``.data.copy_``, which does not bump ``_version``), so the values are kept too."""
        params = tuple(self.model.parameters())
        versions = tuple(p._version for p in params)
        values = tuple(p.detach().clone() for p in params)
        return versions, torch.is_grad_enabled(), values, self._override_version

    def _cache_valid(self) -> bool:
        """Compare the live hyperparameters with the snapshot (no copies on the hot path)."""
        if self._cache is None or self._cache_key is None:
            return False
        old_versions, old_grad, old_values, old_override = self._cache_key
        params = tuple(self.model.parameters())
        return (
            old_override == self._override_version
            and old_grad == torch.is_grad_enabled()
            and old_versions == tuple(p._version for p in params)
            and _same_values(old_values, tuple(p.detach() for p in params))
        )

    def _shared(self) -> bool:
        """One factorisation serves all runs and outputs (shared inputs, equal hyperparameters)."""
        if not (self._allow_shared and self.data.shared_inputs):
            return False
        tensors = [self.lengthscale, self.outputscale, self.noise]
        if self.rq_alpha is not None:
            tensors.append(self.rq_alpha)
        if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
            return False  # equal values now, but each entry needs its own gradient
        return all(bool((t == t[:1, :1]).all()) for t in tensors)  # equal across (run, output)

    def _runs_shared(self) -> bool:
        """One factorisation per output serves all runs: shared inputs and hyperparameters that
        are equal across runs, or expanded over runs (stride 0: fine-tuning's shared parameters,
        whose gradient then flows through the expand)."""
        if not (self._allow_shared and self.data.shared_inputs):
            return False
        tensors = [self.lengthscale, self.outputscale, self.noise]
        if self.rq_alpha is not None:
            tensors.append(self.rq_alpha)
        grad = torch.is_grad_enabled()
        return all(
            t.shape[0] == 1
            or t.stride(0) == 0
            or (not (grad and t.requires_grad) and bool((t == t[:1]).all()))
            for t in tensors
        )

    def _hyper_tensors(self, shared: bool, runs_shared: bool = False):
        ls, os_, noise, alpha = self.lengthscale, self.outputscale, self.noise, self.rq_alpha
        if shared:
            ls, os_, noise = ls[:1, :1], os_[:1, :1], noise[:1, :1]
            alpha = None if alpha is None else alpha[:1, :1]
        elif runs_shared:
            ls, os_, noise = ls[:1], os_[:1], noise[:1]
            alpha = None if alpha is None else alpha[:1]
        return ls, os_, noise, alpha

    def posterior_cache(self) -> dict[str, torch.Tensor]:
        """The posterior's factorisation for the current hyperparameters: the Kronecker form
        of a shared grid (``kron``), one Kronecker form per (run, output) on a shared grid
        (``kron_batch``), else the dense Cholesky factor with alpha = (K + sigma_n^2 I)^-1 y
        and (cached mode) W = L^-1."""
        if self._cache_valid():
            return self._cache
        key = self._hyper_key()
        shared = self._shared()
        ls, os_, noise, alpha = self._hyper_tensors(shared, not shared and self._runs_shared())
        cache = self._shared_kronecker_cache(shared, ls, os_, noise)
        if cache is None:
            batched = self._batched_kronecker(ls, os_, noise, self.residual_targets())
            if batched is not None:
                cache = {
                    "kron_batch": batched,
                    "shared": False,
                    "outputscale": os_,
                    "alpha": batched.alpha.reshape(self.runs, self.num_outputs, -1),
                }
        if cache is None:
            cache = self._dense_cache(shared, ls, os_, noise, alpha)
        self._cache, self._cache_key = cache, key
        return cache

    def _shared_kronecker_cache(self, shared: bool, ls, os_, noise) -> dict | None:
        """The exact Kronecker posterior where every GP shares the grid inputs and the
        hyperparameters (``structure="auto"``, rbf, outside autograd), else None."""
        if not (
            self.structure == "auto"
            and shared
            and self.kernel_name == "rbf"
            and not torch.is_grad_enabled()
        ):
            return None
        axes = grid_axes(self.data.inputs[0])
        if axes is None:
            return None
        kron = KroneckerPosterior(
            axes,
            ls.reshape(-1).expand(self.data.inputs.shape[-1]),
            os_.reshape(()),
            noise.reshape(()),
            self.residual_targets().permute(0, 2, 1),
            GP_JITTER,
        )
        return {
            "kron": kron,
            "shared": True,
            "lambda_min": kron.lambda_min,
            "outputscale": os_,
            "alpha": kron.alpha.flatten(2),
        }

    def _dense_cache(self, shared: bool, ls, os_, noise, alpha) -> dict:
        """Dense Cholesky factor L of K + (sigma_n^2 + jitter) I ``(Rk, mk, N, N)``, alpha and
        the scaled inputs (shared or per run) for the posterior's kernel rows."""
        X = self.data.inputs.unsqueeze(1)  # (Ri, 1, N, d)
        K = kernel_matrix(self.kernel_name, X, X, ls, os_, alpha)  # (Rk, mk, N, N)
        N = K.shape[-1]
        eye = torch.eye(N, dtype=K.dtype, device=K.device)
        K = K + (noise.unsqueeze(-1).unsqueeze(-1) + GP_JITTER) * eye
        L = torch.linalg.cholesky(K)
        y = self.residual_targets().permute(0, 2, 1).unsqueeze(-1)  # (R, m, N, 1)
        coef = torch.cholesky_solve(y, L).squeeze(-1)  # (R, m, N)
        cache = {
            "L": L,
            "alpha": coef,
            "ls": ls,
            "outputscale": os_,
            "rq_alpha": alpha,
            "X": X,
            "shared": shared,
        }
        if shared:
            Xs = X.reshape(-1, X.shape[-1]) / ls.reshape(-1)
            cache["X_scaled"], cache["X_sqnorm"] = Xs, Xs.pow(2).sum(-1)
        elif not torch.is_grad_enabled():
            self._cache_scaled_inputs(cache)
        if self.variance_mode == "cached":
            cache["W"] = torch.linalg.solve_triangular(L, eye.expand_as(L), upper=False)
        return cache

    def _batched_kronecker(self, ls, os_, noise, targets) -> BatchedKroneckerPosterior | None:
        """The Kronecker posterior with one hyperparameter set per (run, output) of
        ``targets (R, N, m)`` when it applies (``structure="auto"``, rbf, one shared grid,
        outside autograd), else None."""
        if (
            self.structure != "auto"
            or self.kernel_name != "rbf"
            or not self.data.shared_inputs
            or torch.is_grad_enabled()
        ):
            return None
        axes = grid_axes(self.data.inputs[0])
        if axes is None:
            return None
        R, m, d = self.runs, self.num_outputs, self.input_dim
        return BatchedKroneckerPosterior(
            axes,
            ls.expand(R, m, 1, d).reshape(R, m, d),
            os_.expand(R, m),
            noise.expand(R, m),
            targets.permute(0, 2, 1),
            GP_JITTER,
        )

    @staticmethod
    def _cache_scaled_inputs(cache: dict) -> None:
        """Per-run factors: the cross kernel's scaled training inputs b = X / l ``(R, mk, N, d)``
        and |b|^2 ``(R, mk, N)`` once in the cache (they do not depend on the query; the
        control loop recomputed them every step: ~9 of ~25 ms per posterior at R = 100, m = 7,
        N = 200, d = 14, measured), up to SCALED_INPUTS_MAX_ELEMENTS (memory). Kernel rows
        from them (kernels.kernel_of_scaled) are bit-identical to kernel_matrix's."""
        X, ls = cache["X"], cache["ls"]
        shape = torch.broadcast_shapes(X.shape, ls.shape)
        if shape.numel() <= SCALED_INPUTS_MAX_ELEMENTS:
            b = X / ls
            cache["X_over_ls"], cache["X_over_ls_sqnorm"] = b, b.pow(2).sum(-1)

    def _solve_ones(self, shared: bool, ls, os_, noise, alpha) -> torch.Tensor:
        """A^-1 1 ``(Rk, mk, N)`` with A = K + (sigma_n^2 + jitter) I: by Kronecker algebra on a
        shared grid with the rbf kernel (N = 10^4 in milliseconds), else by Cholesky."""
        X = self.data.inputs.unsqueeze(1)
        axes = grid_axes(self.data.inputs[0]) if shared and self.kernel_name == "rbf" else None
        if axes is not None and self.structure == "auto":
            ones = torch.ones(1, 1, X.shape[-2], dtype=X.dtype, device=X.device)
            kron = KroneckerPosterior(
                axes,
                ls.reshape(-1).expand(X.shape[-1]),
                os_.reshape(()),
                noise.reshape(()),
                ones,
                GP_JITTER,
            )
            return kron.alpha.flatten(2)
        ones = torch.ones(self.runs, X.shape[-2], self.num_outputs, dtype=X.dtype, device=X.device)
        batched = self._batched_kronecker(ls, os_, noise, ones)
        if batched is not None:
            return batched.alpha.reshape(self.runs, self.num_outputs, -1)
        K = kernel_matrix(self.kernel_name, X, X, ls, os_, alpha)
        eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
        K = K + (noise.unsqueeze(-1).unsqueeze(-1) + GP_JITTER) * eye
        L = torch.linalg.cholesky(K)
        ones = torch.ones(*L.shape[:-1], 1, dtype=K.dtype, device=K.device)
        return torch.cholesky_solve(ones, L).squeeze(-1)

    def residual_targets(self) -> torch.Tensor:
        """y - m(X) ``(R, N, m)``: the targets the zero-mean part of the posterior fits."""
        if self.prior_mean.is_zero:
            return self.data.targets
        return self.data.targets - self.prior_mean.values(self.data.inputs)

    def invalidate(self) -> None:
        """Drop the posterior cache (it is also rebuilt automatically on hyperparameter change)."""
        self._cache = None

    def repeat_runs(self, runs: int) -> MultiOutputGP:
        """This one-run model as ``runs`` identical runs (Monte Carlo runs that share one data
        set: one fit instead of ``runs`` fits of the same data). The hyperparameters are set as
        one value expanded over the runs (an override, :meth:`set_hyperparameters`): the
        transformed parameters of a batched model may differ between runs in the last bit
        (GPyTorch's vectorised softplus), and equal values are what let the posterior factorise
        once per output for all runs."""
        if self.runs != 1:
            raise ShapeError(expected("repeat_runs", "a model of one run", self.runs))
        if not (isinstance(runs, int) and runs >= 1):
            raise ValueRangeError(expected("runs", "an integer >= 1", runs))
        new = self.subset(torch.zeros(runs, dtype=torch.long))
        with torch.no_grad():
            new.set_hyperparameters(
                lengthscale=self.lengthscale.detach(),
                outputscale=self.outputscale.detach(),
                noise=self.noise.detach(),
            )
        new.repeated_runs = True
        return new

    def subset(self, index: torch.Tensor | Sequence[int] | slice) -> MultiOutputGP:
        """The GPs of the runs ``index`` (in that order) as a new model with the same kernel,
        hyperparameter values (incl. a :meth:`set_hyperparameters` override) and data; used to
        simulate Monte Carlo runs in chunks (``sim.batch_size``). Detached copy."""
        idx = torch.arange(self.runs)[index] if isinstance(index, slice) else index
        idx = torch.as_tensor(idx, dtype=torch.long).reshape(-1)
        if idx.numel() == 0 or bool((idx < 0).any()) or bool((idx >= self.runs).any()):
            raise ShapeError(expected("index", f"run indices in [0, {self.runs})", idx.tolist()))
        dev = self.data.targets.device
        d = self.data
        data = TrainingData(
            d.inputs if d.shared_inputs else d.inputs[idx.to(d.inputs.device)],
            d.targets[idx.to(dev)],
            d.noise_std,
            d.box,
        )
        new = type(self)(data, **self._constructor_kwargs(), _estimate_mean=False)
        R = self.runs
        own = self.model.state_dict()
        state = {}
        for key, value in new.model.state_dict().items():
            old = own[key]
            if old.ndim and old.shape[0] == R and value.shape == (idx.numel(), *old.shape[1:]):
                state[key] = old[idx.to(old.device)].detach().clone()
            else:
                state[key] = old.detach().clone()
        new.model.load_state_dict(state)
        new.model.eval()
        with torch.no_grad():  # keep the parent's code path (same arithmetic per run)
            runs_shared = getattr(self, "_runs_shared", lambda: False)
            new._allow_shared = self._shared() or runs_shared()
        if self._override:
            new.set_hyperparameters(
                **{k: v.detach()[idx.to(v.device)].clone() for k, v in self._override.items()}
            )
        if self.prior_mean_std is not None:
            new.prior_mean_std = self.prior_mean_std[idx.to(self.prior_mean_std.device)].clone()
        return new

    def _constructor_kwargs(self) -> dict:
        """The constructor arguments that are not hyperparameter values (those live in the
        state dict): one list for subset(), state() and load(), so they cannot drift."""
        mean = self.prior_mean
        return {
            "kernel": self.kernel_name,
            "ard": self.ard,
            "learn_noise": self.learn_noise,
            "variance_mode": self.variance_mode,
            "structure": self.structure,
            "prior_mean": mean.kind,
            "mean_estimate": mean.estimate,
            # a fixed constant is re-read from the state dict; the constructor only needs one
            "mean_value": mean.constant[0].tolist()
            if mean.estimate == "fixed" and mean.kind == "constant"
            else None,
            "mean_function": mean.function,
        }

    def posterior(
        self, x: torch.Tensor, return_var: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mean and variance of eqs. (3)-(4) at ``x (R, ..., d_in)`` -> ``(R, ..., m)`` each.

        ``x``'s leading dimension is the run (each run has its own GP); it may be 1 to broadcast.
        Differentiable w.r.t. ``x`` and the hyperparameters.
        """
        if x.ndim < 2 or x.shape[-1] != self.input_dim or x.shape[0] not in (1, self.runs):
            raise ShapeError(
                expected(
                    "x", f"a tensor of shape ({self.runs}, ..., {self.input_dim})", tuple(x.shape)
                )
            )
        c = self.posterior_cache()
        R = self.runs
        x = x.expand(R, *x.shape[1:])
        inner = x.shape[1:-1]
        if "kron" in c:
            return self._kronecker_posterior(c, x, return_var)
        if "kron_batch" in c:
            mean, var = c["kron_batch"](x.reshape(R, -1, self.input_dim), return_var)
            mean = mean.reshape(R, *inner, self.num_outputs)
            if not self.prior_mean.is_zero:
                mean = mean + self.prior_mean.values(x)
            return mean, None if var is None else var.reshape(R, *inner, self.num_outputs)
        xf = x.reshape(R, -1, self.input_dim)
        step = _runs_per_block(c, R, xf.shape[1])
        if step >= R:
            mean, var, one_row = self._dense_posterior(c, xf, return_var)
        else:  # per-run factors and many queries: blocks of runs (same arithmetic per run)
            parts = [
                self._dense_posterior(
                    cache_of_runs(c, R, slice(i, i + step)), xf[i : i + step], return_var
                )
                for i in range(0, R, step)
            ]  # concatenated in their (contiguous) layout: the memory layout of one batch
            mean, one_row = torch.cat([p[0] for p in parts]), parts[0][2]
            var = torch.cat([p[1] for p in parts]) if return_var else None
        mean = (mean if one_row else mean.transpose(1, 2)).reshape(R, *inner, self.num_outputs)
        if not self.prior_mean.is_zero:
            mean = mean + self.prior_mean.values(x)
        if not return_var:
            return mean, None
        var = var.transpose(1, 2).expand(R, var.shape[2], self.num_outputs)
        return mean, var.reshape(R, *inner, self.num_outputs)

    def _dense_posterior(
        self, c: dict, x: torch.Tensor, return_var: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None, bool]:
        """The kernel part of eqs. (3)-(4) (no prior mean) at ``x (Rb, Q, d_in)`` from the dense
        cache ``c`` of those ``Rb`` runs, before the layout steps of :meth:`posterior`:
        ``(mean, var, one_row)`` with ``mean (Rb, Q, m)`` for one kernel row for all outputs
        (``one_row``) else ``(Rb, m, Q)``, and ``var (Rb, mk, Q)`` or None."""
        ks = self._cross_kernel(c, x.unsqueeze(1))  # (Rb, mk, Q, N)
        # mean (eq. 3) as products batched over the runs (not einsum, whose contraction path
        # changes with the number of runs, e.g. for one run): the same arithmetic per run
        one_row = ks.shape[1] == 1
        if one_row:
            mean = torch.bmm(ks[:, 0], c["alpha"].mT)  # (Rb, Q, m)
        else:
            mean = (ks @ c["alpha"].unsqueeze(-1)).squeeze(-1)  # (Rb, m, Q)
        return mean, self._posterior_variance(c, ks) if return_var else None, one_row

    def _kronecker_posterior(
        self, c: dict, x: torch.Tensor, return_var: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Eqs. (3)-(4) at x (R, ..., d_in) by the cached Kronecker posterior, (R, ..., m)."""
        R, inner = self.runs, x.shape[1:-1]
        mean, var = c["kron"](x.reshape(R, -1, self.input_dim), return_var)
        mean = mean.reshape(R, *inner, self.num_outputs)
        if not self.prior_mean.is_zero:
            mean = mean + self.prior_mean.values(x)
        if var is None:
            return mean, None
        var = var.unsqueeze(-1).expand(*var.shape, self.num_outputs)
        return mean, var.reshape(R, *inner, self.num_outputs)

    def _cross_kernel(self, c: dict, xq: torch.Tensor) -> torch.Tensor:
        """k(x, X) (R, mk, Q, N) between the queries xq (R, 1, Q, d) and the training inputs."""
        R = xq.shape[0]
        if not c["shared"]:
            if "X_over_ls" in c:  # the training side scaled once (_cache_scaled_inputs)
                return kernel_of_scaled(
                    self.kernel_name,
                    xq / c["ls"],
                    c["X_over_ls"],
                    c["outputscale"],
                    c["rq_alpha"],
                    c["X_over_ls_sqnorm"],
                )
            return kernel_matrix(
                self.kernel_name, xq, c["X"], c["ls"], c["outputscale"], c["rq_alpha"]
            )
        # one factorisation for all runs; the cross products run as one bmm over the runs
        # (not one GEMM over all R*Q rows, whose per-row result depends on the row count in
        # MKL): each run's arithmetic is independent of the batch (see _query_blocks)
        ls = c["ls"].reshape(-1)
        a = xq.reshape(R, -1, self.input_dim) / ls
        Xt = c["X_scaled"].T
        cross = torch.bmm(a, Xt.expand(R, *Xt.shape))
        sq = a.pow(2).sum(-1, keepdim=True) + c["X_sqnorm"] - 2 * cross
        alpha_rq = None if c["rq_alpha"] is None else c["rq_alpha"].reshape(())
        ks = kernel_from_sqdist(self.kernel_name, sq, c["outputscale"].reshape(()), alpha_rq)
        return ks.reshape(R, 1, xq.shape[2], -1)

    def _posterior_variance(self, c: dict, ks: torch.Tensor) -> torch.Tensor:
        """Eq. (4), k(x, x) - |L^-1 k(x)|^2 clamped at 0, ``(R, mk, Q)``, from ks = k(x, X)."""
        R = ks.shape[0]
        prior = c["outputscale"].unsqueeze(-1)  # (Rk, mk, 1): stationary kernels have k(x, x) = s^2
        mk, Q, N = ks.shape[1], ks.shape[2], ks.shape[3]
        if c["L"].shape[0] == 1 and self._allow_shared:
            # One factor (1, mk, N, N) for all runs: fold the runs and queries into one matrix
            # product / triangular solve per output instead of R small ones, in blocks of a
            # fixed size (_query_blocks) so that no query's result depends on the batch size.
            # (Not for a one-run subset() of a per-run model: it keeps its parent's path.)
            rows = ks.permute(1, 0, 2, 3).reshape(mk, R * Q, N)  # (mk, R*Q, N)
            if "W" in c:
                Wt = c["W"][0].mT
                sq = _query_blocks(lambda B: (B @ Wt).pow(2).sum(-1), rows)
            else:
                L0 = c["L"][0]
                sq = _query_blocks(
                    lambda B: torch.linalg.solve_triangular(L0, B.mT, upper=False).pow(2).sum(-2),
                    rows,
                )
            vsq = sq.reshape(mk, R, Q).permute(1, 0, 2)  # (R, mk, Q)
        else:  # a factor per (run, output): batched over the runs, each run on its own
            if "W" in c:
                v = ks @ c["W"].transpose(-1, -2)
            else:
                v = torch.linalg.solve_triangular(
                    c["L"], ks.transpose(-1, -2), upper=False
                ).transpose(-1, -2)
            vsq = v.pow(2).sum(-1)
        return (prior - vsq).clamp_min(0.0)  # (R, mk, Q)

    def posterior_grid(
        self, axes: Sequence[torch.Tensor], return_var: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mean and variance ``(R, Q, m)`` on the full grid ``axes[0] x ... x axes[d-1]``
        (``Q = prod len(axes[i])``, 'ij' order as ``torch.meshgrid``): the same values as
        :meth:`posterior` at those points, computed by separable mode products when the
        Kronecker posterior applies (learning.kronecker.KroneckerPosterior.on_grid), else by
        :meth:`posterior` on the points."""
        if len(axes) != self.input_dim:
            raise ShapeError(expected("axes", f"{self.input_dim} query axes", len(axes)))
        points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(
            -1, self.input_dim
        )
        c = self.posterior_cache()
        R, Q, m = self.runs, points.shape[0], self.num_outputs
        if "kron_batch" in c:
            mean, var = c["kron_batch"].on_grid(list(axes))
            mean = mean.reshape(R, m, Q).transpose(1, 2)
            if not self.prior_mean.is_zero:
                mean = mean + self.prior_mean.values(points.unsqueeze(0))
            return mean, var.reshape(R, m, Q).transpose(1, 2) if return_var else None
        if "kron" not in c:
            return self.posterior(points.unsqueeze(0), return_var)
        mean, var = c["kron"].on_grid(list(axes))
        mean = mean.reshape(R, m, Q).transpose(1, 2)
        if not self.prior_mean.is_zero:
            mean = mean + self.prior_mean.values(points.unsqueeze(0))
        if not return_var:
            return mean, None
        return mean, var.reshape(1, Q, 1).expand(R, Q, m)

    def gpytorch_posterior(
        self, x: torch.Tensor, fast_pred_var: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference path through GPyTorch's own prediction (under exact Cholesky settings);
        ``fast_pred_var`` switches on LOVE. ``x (R, Q, d_in)`` -> ``(R, Q, m)`` each."""
        # GPyTorch keeps its prediction cache (train covariance solve, LOVE factors) across
        # hyperparameter changes made in eval mode; drop it when the values changed.
        values = tuple(p.detach().clone() for p in self.model.parameters())
        if self._gpytorch_values is None or not _same_values(self._gpytorch_values, values):
            self.model.train()
            self._gpytorch_values = values
        self.model.eval()
        xq = x.unsqueeze(1).expand(x.shape[0], self.num_outputs, *x.shape[1:])
        with (
            gpytorch.settings.max_cholesky_size(GP_MAX_CHOLESKY_SIZE),
            gpytorch.settings.fast_pred_var(fast_pred_var),
        ):
            out = self.model(xq)
            mean, var = out.mean, out.variance
        return mean.transpose(1, 2), var.transpose(1, 2)

    # ---------------------------------------------------------------------------- persistence
    #: the constructor arguments that files written before ``constructor_args`` was saved hold
    #: at the top level (format /1 lacks the prior-mean ones: their defaults apply)
    _LEGACY_CONSTRUCTOR_ARGS = (
        "kernel",
        "ard",
        "learn_noise",
        "variance_mode",
        "structure",
        "prior_mean",
        "mean_estimate",
        "mean_value",
    )

    def state(self) -> dict:
        """Everything :meth:`load` needs: every constructor argument (:meth:`_constructor_kwargs`,
        at the top level as in format /2, their names in ``constructor_args``) except the
        mean function's code, the training data and the GPyTorch state dict (the hyperparameter
        values). Plain tensors and builtins; :meth:`save` seals it (ptsf_torch.core.integrity)."""
        kwargs = self._constructor_kwargs()
        kwargs.pop("mean_function")  # code is never saved: load() takes it again
        return {
            "format": _FORMAT,
            **kwargs,
            "constructor_args": list(kwargs),
            "has_mean_function": self.prior_mean.function is not None,
            "prior_mean_std": None
            if self.prior_mean_std is None
            else self.prior_mean_std.detach().cpu(),
            "inputs": self.data.inputs.detach().cpu(),
            "targets": self.data.targets.detach().cpu(),
            "noise_std": self.data.noise_std.detach().cpu(),
            "box": self.data.box.detach().cpu(),
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "gp_model": self.gp_model,
            **self._model_state(),
        }

    def _model_state(self) -> dict:
        """What a subclass saves beyond the constructor arguments and the state dict (tensors
        and builtins; :meth:`_restore_model_state` reads it back). None for the exact GP."""
        return {}

    def _restore_model_state(self, state: dict, device: str | torch.device) -> None:
        """Read back :meth:`_model_state` after the state dict is loaded."""

    def save(self, path: str | Path) -> None:
        """Write :meth:`state` with its integrity hash, atomically."""
        from ptsf_torch.core.integrity import seal
        from ptsf_torch.core.io import atomic_torch_save

        atomic_torch_save(seal(self.state()), path)

    @classmethod
    def load(
        cls, path: str | Path, device: str | torch.device = "cpu", *, mean_function=None
    ) -> MultiOutputGP:
        """Load a saved model; never executes code (``weights_only=True``) and checks the file's
        CRCs and integrity hash first (ptsf_torch.core.integrity). A model saved with
        ``prior_mean="function"`` needs its ``mean_function`` again (code is not saved).

        Raises:
            ArtifactError: the file is missing, damaged, corrupted, unsafe or not a GP
                checkpoint (one line naming the file and the reason).
            ConfigError: ``mean_function`` does not match the saved model.
        """
        from ptsf_torch.core.integrity import load_state

        state = load_state(path, what="GP checkpoint", formats=(_FORMAT, _FORMAT_V1))
        return cls._from_state(state, path=path, device=device, mean_function=mean_function)

    @classmethod
    def _from_state(
        cls,
        state: dict,
        *,
        path: str | Path,
        device: str | torch.device = "cpu",
        mean_function=None,
        what: str = "GP checkpoint",
    ) -> MultiOutputGP:
        """The model of a verified :meth:`state` read from ``path`` (named in errors); the one
        place that rebuilds a model from its saved constructor arguments."""
        from ptsf_torch.core.exceptions import ArtifactError, PTSFError
        from ptsf_torch.core.integrity import artifact_error

        if state.get("format") not in (_FORMAT, _FORMAT_V1):
            raise artifact_error(
                path,
                expected("format", f"{_FORMAT} or {_FORMAT_V1}", state.get("format")),
                what=what,
            )
        _check_mean_function(state, mean_function)
        model_cls = cls._saved_model_class(state, path, what)
        names = cls._checked_state_keys(state, path, what)
        kwargs = {name: state[name] for name in names}
        model_state = {k: v.to(device) for k, v in state["model"].items()}
        tensors = {k: state[k].to(device) for k in _STATE_TENSORS}
        try:
            if state["format"] == _FORMAT_V1:  # 0.1: zero prior mean, no mean parameter
                R, m = tensors["targets"].shape[0], tensors["targets"].shape[-1]
                model_state["mean_module.constant"] = torch.zeros(
                    R, m, dtype=tensors["targets"].dtype, device=device
                )
            data = TrainingData(**tensors)
            gp = model_cls(data, **kwargs, mean_function=mean_function, _estimate_mean=False)
            gp.model.load_state_dict(model_state)
            gp.model.eval()
            gp._restore_model_state(state, device)
            if state.get("prior_mean_std") is not None:
                gp.prior_mean_std = state["prior_mean_std"].to(device)
        except (PTSFError, TypeError, ValueError, RuntimeError, LookupError, AttributeError) as err:
            if isinstance(err, ArtifactError):
                raise
            raise artifact_error(
                path,
                f"its content does not rebuild a GP ({type(err).__name__}: {err})",
                what=what,
            ) from None
        return gp

    @classmethod
    def _saved_model_class(cls, state: dict, path: str | Path, what: str) -> type[MultiOutputGP]:
        """The class of the saved ``gp_model`` (the class whose ``gp_model`` it is: this class
        or a subclass, e.g. learning.sparse.SparseGP, imported with the package; a state written
        before the key existed is an exact GP), refused unless it is ``cls`` or a subclass."""
        from ptsf_torch.core.integrity import artifact_error

        GP_MODELS = _gp_model_classes()
        kind = state.get("gp_model", "exact")
        model_cls = GP_MODELS.get(kind) if isinstance(kind, str) else None
        if model_cls is None or not issubclass(model_cls, cls):
            wanted = [k for k, c in GP_MODELS.items() if issubclass(c, cls)]
            raise artifact_error(path, expected("gp_model", f"one of {wanted}", kind), what=what)
        return model_cls

    @classmethod
    def _checked_state_keys(cls, state: dict, path: str | Path, what: str) -> list[str]:
        """The saved constructor arguments' names, once state's keys and tensors are checked."""
        from ptsf_torch.core.integrity import artifact_error

        if "constructor_args" in state:
            names = state["constructor_args"]
            needed = names
        else:  # written before: the keys it has (/1 has the first four)
            names = [n for n in cls._LEGACY_CONSTRUCTOR_ARGS if n in state]
            needed = cls._LEGACY_CONSTRUCTOR_ARGS[:4]
        if not (
            isinstance(names, (list, tuple))
            and all(isinstance(n, str) for n in names)
            and not {"mean_function", "_estimate_mean"} & set(names)
        ):
            raise artifact_error(
                path, expected("constructor_args", "a list of argument names", names), what=what
            )
        missing = [k for k in (*needed, *_STATE_TENSORS, "model") if k not in state]
        if missing:
            raise artifact_error(
                path, expected("keys", "a GP state", f"missing {missing}"), what=what
            )
        wrong = [k for k in _STATE_TENSORS if not isinstance(state[k], torch.Tensor)]
        if not isinstance(state["model"], dict):
            wrong.append("model")
        else:
            wrong += [
                f"model[{k!r}]"
                for k, v in state["model"].items()
                if not isinstance(v, torch.Tensor)
            ]
        if wrong:
            raise artifact_error(
                path, expected(", ".join(wrong), "tensors", "other values"), what=what
            )
        return names

    def check_inputs(self, x: torch.Tensor) -> None:
        check_finite("x", x)


def _gp_model_classes() -> dict[str, type[MultiOutputGP]]:
    """``gp_model`` name -> class over MultiOutputGP and its subclasses, a class before its own
    subclasses (a subclass that keeps its parent's name does not replace the parent)."""
    out: dict[str, type[MultiOutputGP]] = {}
    todo: list[type[MultiOutputGP]] = [MultiOutputGP]
    while todo:
        cls = todo.pop(0)
        out.setdefault(cls.gp_model, cls)
        todo.extend(cls.__subclasses__())
    return out
