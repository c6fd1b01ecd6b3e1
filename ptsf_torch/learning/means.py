"""Prior means of the GPs of d (paper sec. III-A: d_j ~ GP(m_j, k_j)).

The paper puts all prior knowledge into f and takes m_j = 0. Lemma 1 (Lederer et al. 2019) then
assumes that d_j itself is a sample of the zero-mean GP with kernel k_j; for the paper's
d_2 = 3 cos q1 + 5 sin q2 + 30 + offset and sigma_f = 1 that is far from true, and the bound
fails near the edge of the input box, where the posterior mean reverts to 0 (measured: in 88% of
runs). A prior mean m_j moves the assumption to the residual: Lemma 1 then needs d_j - m_j to be
a sample of GP(0, k_j), and the posterior (eqs. 3-4) becomes

    mu_j(x)      = m_j(x) + k_j(x)^T (K_j + sigma_n^2 I)^-1 (y_j - m_j(X))
    sigma_j^2(x) = unchanged.

Kinds (``PRIOR_MEANS``):

- ``zero``: m_j = 0 (the paper).
- ``constant``: m_j = c_j per run and output, with ``estimate``
    - ``ml``: the maximiser of the marginal likelihood. For fixed kernel hyperparameters it has the
      closed form (generalised least squares) c_j = 1^T A_j^-1 y_j / 1^T A_j^-1 1 with
      A_j = K_j + sigma_n^2 I; with ``gp.optimize`` it is learnt jointly with the kernel
      hyperparameters and then set to that closed form at the fitted kernel. Its posterior std is
      (1^T A_j^-1 1)^(-1/2) (``MultiOutputGP.prior_mean_std``).
    - ``data_mean``: the mean of the targets.
    - ``fixed``: a given value (one number, or one per output).
  *What this does to Lemma 1*: with ``fixed`` the lemma applies unchanged to d_j - c_j. With an
  estimated c (``ml``, ``data_mean``) the constant is chosen from the same data (empirical
  Bayes): the lemma's probability is conditional on c being the prior mean and ignores the
  estimation error of c, whose posterior std is ``prior_mean_std`` (0.074 for the paper's grid and
  kernel, where the bound's sqrt(beta) = 10.9). The uniform bound check (learning.coverage)
  measures whether the bound held.
- ``function``: m_j(x) = a user function of the GP input (e.g. a nominal model of d), mapping
  ``(R, ..., d_in)`` to ``(R, ..., m)``. Lemma 1 applies to d - m; the Lipschitz constant of the
  posterior mean gains the function's (its ``lipschitz`` attribute if it has one, else estimated
  by the bound from gradients, see learning.bound).
"""

from __future__ import annotations

from collections.abc import Callable

import gpytorch
import torch

from ptsf_torch.core.checks import as_vector
from ptsf_torch.core.exceptions import ConfigError, ShapeError, expected

__all__ = ["PRIOR_MEANS", "MEAN_ESTIMATES", "PriorMean"]

PRIOR_MEANS = ("zero", "constant", "function")
MEAN_ESTIMATES = ("ml", "data_mean", "fixed")


class PriorMean(gpytorch.means.Mean):
    """m(x) of R x m GPs, usable both as a GPyTorch mean module (inputs ``(R, m, N, d_in)`` ->
    ``(R, m, N)``) and by ptsf_torch's own posterior (:meth:`values`: ``(R, ..., d_in)`` ->
    ``(R, ..., m)``).

    The constant is a parameter ``constant (R, m)`` (zero for the kinds ``zero`` and ``function``);
    it is learnable only for ``constant`` with ``estimate="ml"`` while a GP is fitted.

    >>> mean = PriorMean("constant", torch.Size([3, 2]), estimate="fixed", value=[1.0, 2.0])
    >>> mean.values(torch.zeros(3, 5, 2)).shape
    torch.Size([3, 5, 2])
    """

    def __init__(
        self,
        kind: str,
        batch_shape: torch.Size,
        *,
        estimate: str = "ml",
        value: float | list[float] | None = None,
        function: Callable[[torch.Tensor], torch.Tensor] | None = None,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        if kind not in PRIOR_MEANS:
            raise ConfigError(expected("prior_mean", f"one of {list(PRIOR_MEANS)}", kind))
        if estimate not in MEAN_ESTIMATES:
            raise ConfigError(expected("mean_estimate", f"one of {list(MEAN_ESTIMATES)}", estimate))
        fixed = kind == "constant" and estimate == "fixed"
        if fixed != (value is not None):
            raise ConfigError(
                expected(
                    "mean_value",
                    "a number or one per output exactly when prior_mean='constant' and "
                    "mean_estimate='fixed'",
                    value,
                )
            )
        if (kind == "function") != (function is not None) or (
            function is not None and not callable(function)
        ):
            raise ConfigError(
                expected(
                    "mean_function",
                    "a callable (R, ..., d_in) -> (R, ..., m) exactly when prior_mean='function'",
                    function,
                )
            )
        self.kind, self.estimate, self.function = kind, estimate, function
        R, m = batch_shape
        constant = torch.zeros(R, m, dtype=dtype, device=device)
        if fixed:
            constant[:] = as_vector("mean_value", value, m, dtype=dtype).to(device)
        self.register_parameter("constant", torch.nn.Parameter(constant, requires_grad=False))

    @property
    def learnable(self) -> bool:
        """The constant is fitted by the marginal likelihood (``constant`` + ``ml``)."""
        return self.kind == "constant" and self.estimate == "ml"

    @property
    def is_zero(self) -> bool:
        return self.kind == "zero"

    def values(self, x: torch.Tensor) -> torch.Tensor:
        """m(x) ``(R, ..., m)`` at GP inputs ``x (R or 1, ..., d_in)``."""
        R, m = self.constant.shape
        c = self.constant.reshape(R, *([1] * (x.ndim - 2)), m)
        out = c.expand(R, *x.shape[1:-1], m)
        if self.function is not None:
            fx = self.function(x)
            if fx.shape[-1] != m or fx.shape[1:-1] != x.shape[1:-1]:
                raise ShapeError(
                    expected(
                        "mean_function(x)",
                        f"shape (R, {', '.join(map(str, x.shape[1:-1]))}, {m})",
                        tuple(fx.shape),
                    )
                )
            out = out + fx
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """GPyTorch layout: ``x (R, m, N, d_in)`` (the same inputs for every output) ->
        ``(R, m, N)``."""
        return self.values(x[:, 0]).transpose(-1, -2)
