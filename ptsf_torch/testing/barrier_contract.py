"""The contract every :class:`~ptsf_torch.safety.Barrier` must satisfy, as a pytest base class.

A barrier maps positions ``x1 (..., m)`` to ``h (..., d_h)``; the barrier chain (safety.chain)
uses its value, its Jacobian ``dh/dx1 (..., d_h, m)`` and its curvature ``v^T (d^2 h_i) v``
``(..., d_h)``, analytic where a subclass overrides them, autograd otherwise. The checks compare
each against an independent reference: reverse-mode autograd of ``__call__`` point by point
(``torch.autograd.functional``), central finite differences, and the chain's generic
nested-autograd path of order n = 2 against its closed-form fast path.

Subclass :class:`BarrierContract` in a test file and override :meth:`BarrierContract.make_barrier`
(and :meth:`BarrierContract.sample_points` if h is only defined on part of R^m)::

    from ptsf_torch.testing import BarrierContract

    class TestDiscBarrier(BarrierContract):
        dtypes = (torch.float64, torch.float32)  # dtypes the barrier must keep

        def make_barrier(self):
            return DiscBarrier(centre=[1.5, 0.0], radius=0.8)

pytest then collects every ``test_...`` method below for ``TestDiscBarrier``.
"""

from __future__ import annotations

import pytest
import torch

from ptsf_torch.core.exceptions import ShapeError
from ptsf_torch.safety.blowup import WindowSchedule
from ptsf_torch.safety.chain import BarrierChain
from ptsf_torch.safety.gains import GainPolicy

__all__ = ["BarrierContract"]

F64 = torch.float64


class BarrierContract:
    """Pytest checks of a barrier (module docstring); override :meth:`make_barrier` and,
    where your barrier needs them, the tolerance attributes below::

        class TestMyBarrier(BarrierContract):
            def make_barrier(self):
                return MyBarrier(...)
    """

    #: test points are drawn uniformly from [-q_range, q_range]^m (see sample_points)
    q_range: float = 1.5
    #: dtypes the barrier's outputs must keep (the input's dtype)
    dtypes: tuple[torch.dtype, ...] = (torch.float64,)
    #: device of the test inputs (outputs must stay on it)
    device: str = "cpu"
    #: batched against point-by-point evaluation
    tol_batch: float = 1e-13
    #: jacobian() and curvature() against autograd of __call__
    tol_autograd: float = 1e-10
    #: central-difference step and tolerance of the Jacobian
    fd_step: float = 1e-6
    tol_fd: float = 1e-7
    #: chain fast path (closed form from h, J, curvature) against the generic autograd chain
    rtol_chain: float = 1e-11
    atol_chain: float = 1e-9

    def make_barrier(self):
        """The barrier under test (called once per test; cache it if it is expensive)."""
        raise NotImplementedError("override make_barrier() to return the barrier under test")

    def sample_points(self, barrier, batch=(4,), seed: int = 0, dtype=F64) -> torch.Tensor:
        """Test positions ``(*batch, m)`` where h is defined (default: uniform in the cube)."""
        gen = torch.Generator().manual_seed(seed)
        q = (2 * torch.rand(*batch, barrier.input_dim, generator=gen, dtype=F64) - 1) * self.q_range
        return q.to(dtype=dtype, device=self.device)

    # ------------------------------------------------------------------------------ helpers
    def _directions(self, barrier, batch=(4,), seed: int = 100) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed)
        v = torch.randn(*batch, barrier.input_dim, generator=gen, dtype=F64)
        return v.to(self.device)

    @staticmethod
    def _autograd_jacobian(barrier, q: torch.Tensor) -> torch.Tensor:
        """dh/dx1 ``(d_h, m)`` at one point ``q (m,)`` by reverse-mode autograd of __call__."""
        return torch.autograd.functional.jacobian(lambda z: barrier(z), q)

    @staticmethod
    def _autograd_curvature(barrier, q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """v^T (d^2 h_i / dx1^2) v ``(d_h,)`` at one point from each output's Hessian."""
        out = []
        for i in range(barrier.dim):
            H = torch.autograd.functional.hessian(lambda z, i=i: barrier(z)[i], q)
            out.append(v @ H @ v)
        return torch.stack(out)

    # -------------------------------------------------------------------------------- checks
    def test_output_shapes_and_names(self):
        barrier = self.make_barrier()
        m, d_h = barrier.input_dim, barrier.dim
        assert d_h >= 1 and len(barrier.names) == d_h
        assert all(isinstance(name, str) for name in barrier.names)
        q = self.sample_points(barrier, batch=(3, 5))
        v = self._directions(barrier, batch=(3, 5))
        assert barrier(q).shape == (3, 5, d_h)
        assert barrier.jacobian(q).shape == (3, 5, d_h, m)
        assert barrier.curvature(q, v).shape == (3, 5, d_h)
        assert barrier(q[0, 0]).shape == (d_h,)  # unbatched
        assert barrier.jacobian(q[0, 0]).shape == (d_h, m)
        assert barrier.curvature(q[0, 0], v[0, 0]).shape == (d_h,)

    def test_batched_evaluation_matches_pointwise(self):
        barrier = self.make_barrier()
        q = self.sample_points(barrier, batch=(3, 4), seed=1)
        v = self._directions(barrier, batch=(3, 4), seed=101)
        h, J, curv = barrier(q), barrier.jacobian(q), barrier.curvature(q, v)
        tol = dict(rtol=self.tol_batch, atol=self.tol_batch)
        for i in range(3):
            for j in range(4):
                torch.testing.assert_close(h[i, j], barrier(q[i, j]), **tol)
                torch.testing.assert_close(J[i, j], barrier.jacobian(q[i, j]), **tol)
                torch.testing.assert_close(curv[i, j], barrier.curvature(q[i, j], v[i, j]), **tol)

    def test_values_are_finite(self):
        barrier = self.make_barrier()
        q = self.sample_points(barrier, batch=(64,), seed=2)
        v = self._directions(barrier, batch=(64,), seed=102)
        for name, value in (
            ("h", barrier(q)),
            ("jacobian", barrier.jacobian(q)),
            ("curvature", barrier.curvature(q, v)),
        ):
            assert bool(torch.isfinite(value).all()), name

    def test_jacobian_matches_autograd(self):
        barrier = self.make_barrier()
        q = self.sample_points(barrier, batch=(4,), seed=3)
        J = barrier.jacobian(q)
        ref = torch.stack([self._autograd_jacobian(barrier, qi) for qi in q])
        torch.testing.assert_close(J, ref, rtol=self.tol_autograd, atol=self.tol_autograd)

    def test_jacobian_matches_finite_differences(self):
        barrier = self.make_barrier()
        q = self.sample_points(barrier, batch=(4,), seed=4)
        e, eye = self.fd_step, torch.eye(barrier.input_dim, dtype=F64, device=self.device)
        fd = torch.stack([(barrier(q + e * d) - barrier(q - e * d)) / (2 * e) for d in eye], -1)
        torch.testing.assert_close(barrier.jacobian(q), fd, rtol=0, atol=self.tol_fd)

    def test_curvature_matches_autograd_hessian(self):
        """curvature(x1, v) = v^T (d^2 h_i / dx1^2) v for every output i."""
        barrier = self.make_barrier()
        q = self.sample_points(barrier, batch=(3,), seed=5)
        v = self._directions(barrier, batch=(3,), seed=105)
        curv = barrier.curvature(q, v)
        ref = torch.stack([self._autograd_curvature(barrier, qi, vi) for qi, vi in zip(q, v)])
        torch.testing.assert_close(curv, ref, rtol=self.tol_autograd, atol=self.tol_autograd)

    def test_terms_equal_the_separate_calls(self):
        """``terms(x1, v)`` (the chain's one-call fast path) returns exactly the values of
        ``__call__``, ``jacobian`` and ``curvature`` (bit for bit: a shared kinematics pass must
        not change the arithmetic)."""
        barrier = self.make_barrier()
        q = self.sample_points(barrier, batch=(3, 2), seed=4)
        v = self._directions(barrier, batch=(3, 2), seed=104)
        h, J, curv = barrier.terms(q, v)
        assert torch.equal(h, barrier(q))
        assert torch.equal(J, barrier.jacobian(q))
        assert torch.equal(curv, barrier.curvature(q, v))

    def test_rate_is_the_directional_derivative_of_h(self):
        """``rate(x1, v)`` = (h, (dh/dx_1) v): equal to forward-mode differentiation of
        ``__call__`` (torch.func.jvp, what the chain uses otherwise) bit for bit where the
        barrier declares ``closed_form_rate``, to ``tol_autograd`` against the Jacobian."""
        barrier = self.make_barrier()
        q = self.sample_points(barrier, batch=(5, 3), seed=8)
        v = self._directions(barrier, batch=(5, 3), seed=108)
        h, dh = barrier.rate(q, v)
        ref_h, ref_dh = torch.func.jvp(barrier.__call__, (q,), (v,))
        assert torch.equal(h, barrier(q))
        if barrier.closed_form_rate:
            assert torch.equal(h, ref_h) and torch.equal(dh, ref_dh)
        Jv = (barrier.jacobian(q) @ v.unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(dh, Jv, rtol=self.tol_autograd, atol=self.tol_autograd)

    def test_chain_fast_path_matches_generic_autograd_chain(self):
        """The n = 2 constraint A u >= b from h, jacobian() and curvature() (closed form) equals
        the one the chain derives by nested autograd of __call__ alone (safety.chain)."""
        barrier = self.make_barrier()
        m, R = barrier.input_dim, 4
        gen = torch.Generator().manual_seed(6)
        x = torch.cat(
            [
                self.sample_points(barrier, (R,), seed=6),
                torch.randn(R, m, generator=gen, dtype=F64),
            ],
            -1,
        )
        f = torch.randn(R, m, generator=gen, dtype=F64)
        g = torch.randn(R, m, m, generator=gen, dtype=F64)
        mu, eta = (
            torch.randn(R, m, generator=gen, dtype=F64),
            torch.rand(R, m, generator=gen, dtype=F64),
        )
        out = []
        for fast in (True, False):
            chain = BarrierChain(
                barrier,
                order=2,
                dof=m,
                schedule=WindowSchedule([(0.0, 1.0)], 2.0),
                gains=GainPolicy(fixed=1.7, c_last=0.8),
                dt=1e-3,
                fast=fast,
            )
            chain.start_window(0, 0.0, x)
            out.append(chain.constraint(0.3, x, f, g, mu, eta))
        for name, a, b in zip(("A", "b", "h"), *out):
            torch.testing.assert_close(a, b, rtol=self.rtol_chain, atol=self.atol_chain, msg=name)

    def test_dtype_and_device_are_kept(self):
        barrier = self.make_barrier()
        for dtype in self.dtypes:
            q = self.sample_points(barrier, batch=(2,), seed=7, dtype=dtype)
            v = self._directions(barrier, batch=(2,)).to(dtype)
            for name, value in (
                ("h", barrier(q)),
                ("jacobian", barrier.jacobian(q)),
                ("curvature", barrier.curvature(q, v)),
            ):
                assert value.dtype == dtype, (name, dtype)
                assert value.device == q.device, (name, dtype)

    def test_a_full_state_or_wrong_width_is_a_shape_error(self):
        """Passing x (..., m*n) instead of x1 (..., m) names the fix (x[..., :m])."""
        barrier = self.make_barrier()
        m = barrier.input_dim
        for width in (2 * m, m + 1):
            x = torch.zeros(3, width, dtype=F64, device=self.device)
            with pytest.raises(ShapeError, match=rf"x\[\.\.\., :{m}\]"):
                barrier(x)
            with pytest.raises(ShapeError, match=rf"x\[\.\.\., :{m}\]"):
                barrier.terms(x, x)
        if m > 1:
            with pytest.raises(ShapeError):
                barrier(torch.zeros(3, m - 1, dtype=F64, device=self.device))
