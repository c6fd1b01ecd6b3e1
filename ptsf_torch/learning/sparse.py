"""Sparse GPs for large scattered data: SGPR (Titsias 2009, "Variational learning of inducing
variables in sparse Gaussian processes"), batched over Monte Carlo runs and outputs like
:class:`~ptsf_torch.learning.gp.MultiOutputGP` (whose GPyTorch kernel, likelihood and prior
mean it reuses; only the marginal likelihood and the posterior differ).

With M inducing inputs Z (a seeded subset of each run's training inputs, fixed), K_ZZ,
K_ZX = K_XZ^T, the residual r = y - m(X) and the noise variance sigma_n^2:

    Sigma   = (K_ZZ + sigma_n^-2 K_ZX K_XZ)^-1
    mu(x)   = m(x) + sigma_n^-2 k_xZ Sigma K_ZX r                      O(M) per query
    s^2(x)  = k(x, x) - k_xZ (K_ZZ^-1 - Sigma) k_Zx                    O(M^2) per query

computed with L_Z = chol(K_ZZ) and L_A = chol(I + sigma_n^-2 L_Z^-1 K_ZX K_XZ L_Z^-T):
mu(x) = k_xZ w, s^2(x) = k(x, x) - |L_Z^-1 k_Zx|^2 + |L_A^-1 L_Z^-1 k_Zx|^2. Building it costs
O(N M^2) per GP (K_ZX K_XZ accumulated over blocks of the data: memory O(M^2 + M block)).
``fit`` maximises the collapsed evidence lower bound

    F = log N(r | 0, Q_XX + sigma_n^2 I) - tr(K_XX - Q_XX) / (2 sigma_n^2),   Q_XX = K_XZ K_ZZ^-1 K_ZX

(per data point, the same normalisation as the exact GP's marginal likelihood) with the
optimiser, learning rate, steps and constraints of :meth:`MultiOutputGP.fit`; with
``fit_points`` set, F of a seeded subsample of that many points per run (O(fit_points M^2) per
step), while the ml mean and the posterior use every point. With Z = X
(M >= N) F is the exact marginal likelihood and the posterior the exact one (tested).

Why SGPR and not SVGP: for a Gaussian likelihood the collapsed bound has the optimal
variational distribution in closed form, so the fit has only the kernel hyperparameters to
learn (no M(M+1)/2 variational parameters per GP, no minibatch noise), and its posterior is
deterministic given the hyperparameters. Its O(N M^2) is one affordable pass for the posterior
at N = 5 * 10^4 with M in the hundreds, but not per optimiser step: the fit there uses
``fit_points`` (docs/performance.md).

Lemma 1 (Lederer et al.) is stated for the exact posterior only: the error bound of this model
is the split-conformal calibration of learning.calibration (held-out data), not Lemma 1.
"""

from __future__ import annotations

import math

import torch

from ptsf_torch.core.exceptions import ConfigError, ShapeError, expected
from ptsf_torch.core.settings import GP_JITTER
from ptsf_torch.learning.data import TrainingData
from ptsf_torch.learning.gp import MultiOutputGP
from ptsf_torch.learning.kernels import kernel_matrix
from ptsf_torch.learning.kronecker_mll import one_thread

__all__ = ["SparseGP", "GP_MODELS", "INDUCING_JITTER"]

#: relative jitter on K_ZZ (inducing points drawn from the data may lie close together)
INDUCING_JITTER = 1e-8
#: kernel elements (runs x outputs x M x training points) per block of the O(N M^2)
#: accumulations (128 MB per temporary)
DATA_BLOCK_ELEMENTS = 2**24


def _seeded_subsets(inputs: torch.Tensor, k: int, g: torch.Generator) -> torch.Tensor:
    """Sorted indices ``(1 or R, k)`` of k of the N points of ``inputs (1 or R, N, d)`` per
    run, drawn without replacement from ``g``."""
    Ri, N, _ = inputs.shape
    idx = torch.stack([torch.randperm(N, generator=g)[:k] for _ in range(Ri)])
    return idx.sort(-1).values.to(inputs.device)


def _gather(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``values (R, N, c)`` at the points ``idx (1 or R, k)`` of each run: ``(R, k, c)``."""
    idx = idx.expand(values.shape[0], -1) if values.shape[0] != idx.shape[0] else idx
    return torch.gather(values, 1, idx.unsqueeze(-1).expand(-1, -1, values.shape[-1]))


class SparseGP(MultiOutputGP):
    """SGPR with ``inducing_points`` (M) inducing inputs per run; the other arguments are
    :class:`MultiOutputGP`'s (kernel any of the registry's; ``structure`` and ``variance_mode``
    do not apply). ``posterior(x)`` returns the same shapes as the exact GP's."""

    gp_model = "sgpr"

    def __init__(
        self,
        data: TrainingData,
        *args,
        inducing_points: int = 512,
        seed: int = 0,
        fit_points: int | None = None,
        **kwargs,
    ) -> None:
        for name, value, allow_none in (
            ("inducing_points", inducing_points, False),
            ("fit_points", fit_points, True),
        ):
            if not (allow_none and value is None) and not (isinstance(value, int) and value >= 1):
                what = "an integer >= 1" + (" or null (all points)" if allow_none else "")
                raise ConfigError(expected(name, what, value))
        M = min(inducing_points, data.num_points)
        g = torch.Generator().manual_seed(int(seed))
        inducing = _gather(data.inputs, _seeded_subsets(data.inputs, M, g))
        # plain attributes, set before Module.__init__ (the constructor estimates the mean)
        self.num_inducing, self.seed, self.inducing = M, int(seed), inducing
        self.fit_points = fit_points
        self._fit_index = None
        if fit_points is not None and fit_points < data.num_points:
            self._fit_index = _seeded_subsets(data.inputs, fit_points, g)
        super().__init__(data, *args, **kwargs)

    # ------------------------------------------------------------------ marginal likelihood
    def ml_grid_axes(self):
        return None

    def _fit_threads(self, axes):
        """One intra-op thread (kronecker_mll.one_thread): the step's products are M x M and
        M x block, and on the shared 2-core machine a second thread waited on the busy core
        (at N = 10,000, fit_points = 2,000, M = 128: 1.2-2.6 s per step on one thread, 3.7-6.6
        s on two, load ~13)."""
        return one_thread()

    def _kzz_chol(self, ls, os_) -> torch.Tensor:
        Z = self.inducing.unsqueeze(1)  # (Ri, 1, M, d)
        Kzz = kernel_matrix(self.kernel_name, Z, Z, ls, os_, self.rq_alpha)  # (R, m, M, M)
        eye = torch.eye(Kzz.shape[-1], dtype=Kzz.dtype, device=Kzz.device)
        jitter = INDUCING_JITTER * os_.unsqueeze(-1).unsqueeze(-1) + GP_JITTER
        return torch.linalg.cholesky(Kzz + jitter * eye)

    def _statistics(self, ls, os_, residual, inputs: torch.Tensor | None = None):
        """L_Z, P = L_Z^-1 K_ZX K_XZ L_Z^-T ``(R, m, M, M)``, b = L_Z^-1 K_ZX r ``(R, m, M, k)``
        for ``residual (R, m, N, k)`` at ``inputs (1 or R, N, d)`` (default: the training
        inputs) and tr(Q_XX) ``(R, m)``, accumulated over blocks of the data."""
        LZ = self._kzz_chol(ls, os_)
        X = (self.data.inputs if inputs is None else inputs).unsqueeze(1)
        Z = self.inducing.unsqueeze(1)
        M = Z.shape[-2]
        block = max(256, DATA_BLOCK_ELEMENTS // (self.runs * self.num_outputs * M))
        G, Kr = 0.0, 0.0  # K_ZX K_XZ (one GEMM per block), K_ZX r
        for j in range(0, X.shape[-2], block):
            Kzx = kernel_matrix(
                self.kernel_name, Z, X[..., j : j + block, :], ls, os_, self.rq_alpha
            )  # (R, m, M, n)
            G = G + Kzx @ Kzx.mT
            Kr = Kr + Kzx @ residual[..., j : j + block, :]
        V = torch.linalg.solve_triangular(LZ, G, upper=False)
        P = torch.linalg.solve_triangular(LZ, V.mT, upper=False)  # L_Z^-1 G L_Z^-T
        P = 0.5 * (P + P.mT)
        b = torch.linalg.solve_triangular(LZ, Kr, upper=False)
        trQ = torch.diagonal(P, dim1=-2, dim2=-1).sum(-1)  # tr(K_ZZ^-1 G) = tr Q_XX
        return LZ, P, b, trQ

    def _data_statistics(self):
        """L_Z, P and b for the columns [y, 1] ``(R, m, M, 2)`` at the current kernel
        hyperparameters, outside autograd; kept for the hyperparameter values they were
        computed for (the ml mean and the posterior cache share one O(N M^2) pass)."""
        ls, os_, noise = (t.detach() for t in (self.lengthscale, self.outputscale, self.noise))
        key = (ls.clone(), os_.clone(), noise.clone())
        old = getattr(self, "_stats", None)
        if old is not None and all(torch.equal(a, b) for a, b in zip(old[0], key)):
            return old[1]
        with torch.no_grad():
            y = self.data.targets.permute(0, 2, 1)
            cols = torch.stack([y, torch.ones_like(y)], -1)  # (R, m, N, 2)
            LZ, P, b, _ = self._statistics(ls, os_, cols)
        self._stats = (key, (LZ, P, b))
        return LZ, P, b

    def neg_mll(self, axes=None) -> torch.Tensor:
        """Minus the collapsed bound F per data point ``(R, m)`` (module docstring), of the
        ``fit_points`` subsample when one is set (what :meth:`fit` maximises: its cost is
        O(fit_points M^2) per step; the posterior uses every point)."""
        ls = self.model.covar_module.base_kernel.lengthscale
        os_ = self.model.covar_module.outputscale
        noise = self.likelihood.noise.squeeze(-1)  # (R, m)
        X, Y = self.data.inputs, self.data.targets
        if self._fit_index is not None:
            X, Y = _gather(X, self._fit_index), _gather(Y, self._fit_index)
            X = X[:1] if self.data.shared_inputs else X
        residual = (Y - self.prior_mean.values(X)).permute(0, 2, 1)
        _, P, b, trQ = self._statistics(ls, os_, residual.unsqueeze(-1), X)
        N, M = residual.shape[-1], P.shape[-1]
        eye = torch.eye(M, dtype=P.dtype, device=P.device)
        LA = torch.linalg.cholesky(eye + P / noise[..., None, None])
        c = torch.linalg.solve_triangular(LA, b, upper=False).squeeze(-1)
        quad = (residual.pow(2).sum(-1) - c.pow(2).sum(-1) / noise) / noise
        logdet = 2 * torch.log(torch.diagonal(LA, dim1=-2, dim2=-1)).sum(-1) + N * torch.log(noise)
        trace = (N * os_ - trQ) / noise  # k(x, x) = s^2 for the stationary kernels
        return (quad + logdet + N * math.log(2 * math.pi) + trace) / (2 * N)

    # ----------------------------------------------------------------------------- posterior
    def _ml_mean_terms(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """1^T A^-1 y and 1^T A^-1 1 of the ``ml`` constant mean (the maximiser of the collapsed
        bound over c; its trace term does not depend on c) with A = Q_XX + sigma_n^2 I, by
        Woodbury in O(N M^2)."""
        _, P, b = self._data_statistics()
        noise = self.noise
        eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
        LA = torch.linalg.cholesky(eye + P / noise[..., None, None])
        c = torch.linalg.solve_triangular(LA, b, upper=False)  # (R, m, M, 2)
        N = y.shape[-1]
        num = (y.sum(-1) - (c[..., 0] * c[..., 1]).sum(-1) / noise) / noise
        den = (N - c[..., 1].pow(2).sum(-1) / noise) / noise
        return num, den

    def posterior_cache(self) -> dict[str, torch.Tensor]:
        """w = sigma_n^-2 L_Z^-T L_A^-T L_A^-1 b (mean weights), L_Z and L_A^-1 L_Z^-1."""
        if self._cache_valid():
            return self._cache
        key = self._hyper_key()
        ls, os_, noise = self.lengthscale, self.outputscale, self.noise
        if self.prior_mean.function is None and not torch.is_grad_enabled():
            LZ, P, b2 = self._data_statistics()  # r = y - c: b = b_y - c b_1
            b = b2[..., :1] - self.prior_mean.constant.unsqueeze(-1).unsqueeze(-1) * b2[..., 1:]
        else:
            residual = self.residual_targets().permute(0, 2, 1)
            LZ, P, b, _ = self._statistics(ls, os_, residual.unsqueeze(-1))
        eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
        LA = torch.linalg.cholesky(eye + P / noise[..., None, None])
        c = torch.linalg.solve_triangular(LA, b, upper=False)
        u = torch.linalg.solve_triangular(LA.mT, c, upper=True)
        w = torch.linalg.solve_triangular(LZ.mT, u, upper=True).squeeze(-1) / noise.unsqueeze(-1)
        W1 = torch.linalg.solve_triangular(LZ, eye.expand_as(LZ), upper=False)  # L_Z^-1
        W2 = torch.linalg.solve_triangular(LA, W1, upper=False)  # L_A^-1 L_Z^-1
        cache = {
            "sparse": True,
            "shared": False,
            "W1": W1,
            "W2": W2,
            "w": w,
            "alpha": w,
            "ls": ls,
            "outputscale": os_,
        }
        self._cache, self._cache_key = cache, key
        return cache

    def posterior(self, x: torch.Tensor, return_var: bool = True):
        """Mean and variance ``(R, ..., m)`` at ``x (R or 1, ..., d_in)`` (module docstring):
        O(M) per query and output for the mean, O(M^2) for the variance."""
        self._check_query(x)
        c = self.posterior_cache()
        R, m = self.runs, self.num_outputs
        x = x.expand(R, *x.shape[1:])
        inner = x.shape[1:-1]
        xf = x.reshape(R, 1, -1, self.input_dim)
        Kxz = kernel_matrix(
            self.kernel_name,
            xf,
            self.inducing.unsqueeze(1),
            c["ls"],
            c["outputscale"],
            self.rq_alpha,
        )  # (R, m, Q, M)
        mean = (Kxz @ c["w"].unsqueeze(-1)).squeeze(-1).transpose(1, 2)  # (R, Q, m)
        mean = mean.reshape(R, *inner, m)
        if not self.prior_mean.is_zero:
            mean = mean + self.prior_mean.values(x)
        if not return_var:
            return mean, None
        v1 = c["W1"] @ Kxz.mT  # (R, m, M, Q): O(M^2) per query and output
        v2 = c["W2"] @ Kxz.mT
        prior = c["outputscale"].unsqueeze(-1)
        var = (prior - v1.pow(2).sum(-2) + v2.pow(2).sum(-2)).clamp_min(0.0)
        return mean, var.transpose(1, 2).reshape(R, *inner, m)

    def _check_query(self, x: torch.Tensor) -> None:
        if x.ndim < 2 or x.shape[-1] != self.input_dim or x.shape[0] not in (1, self.runs):
            raise ShapeError(
                expected(
                    "x", f"a tensor of shape ({self.runs}, ..., {self.input_dim})", tuple(x.shape)
                )
            )

    def posterior_grid(self, axes, return_var: bool = True):
        points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(
            -1, self.input_dim
        )
        return self.posterior(points.unsqueeze(0), return_var)

    def subset(self, index) -> SparseGP:
        """The GPs of the runs ``index`` (chunked simulation), with their inducing inputs."""
        idx = torch.arange(self.runs)[index] if isinstance(index, slice) else index
        idx = torch.as_tensor(idx, dtype=torch.long).reshape(-1)
        new = super().subset(idx)
        if not self.data.shared_inputs:
            new.inducing = self.inducing[idx.to(self.inducing.device)]
        new._cache = None
        return new

    def _model_state(self) -> dict:
        """The inducing inputs ``(1 or R, M, d)`` as they are (a reloaded model does not
        depend on the seeded draw reproducing them)."""
        return {"inducing": self.inducing.detach().cpu()}

    def _restore_model_state(self, state: dict, device: str | torch.device) -> None:
        Z = state.get("inducing")
        if not (isinstance(Z, torch.Tensor) and Z.shape == self.inducing.shape):
            got = tuple(Z.shape) if isinstance(Z, torch.Tensor) else type(Z).__name__
            raise ShapeError(
                expected("inducing", f"a tensor of shape {tuple(self.inducing.shape)}", got)
            )
        self.inducing = Z.to(device=device, dtype=self.inducing.dtype)
        self._stats = None
        self._cache = None

    def _constructor_kwargs(self) -> dict:
        return {
            **super()._constructor_kwargs(),
            "inducing_points": self.num_inducing,
            "seed": self.seed,
            "fit_points": self.fit_points,
        }


#: ``gp.model`` name -> GP class (the constructor takes MultiOutputGP's arguments, plus the
#: model's own: ``inducing_points`` for sgpr)
GP_MODELS: dict[str, type[MultiOutputGP]] = {"exact": MultiOutputGP, "sgpr": SparseGP}
