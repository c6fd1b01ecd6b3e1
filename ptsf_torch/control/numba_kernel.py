"""The exported controller's in-window step as one numba ``@njit`` kernel over R robots.

The same math as ``ExportedController._window_step`` (ptsf_torch.control.export) preceded by its
nominal law, row by row, in the same operation order where it matters for round-off (phi as
``(T / (T - s))**2 + alpha s**2``, dphi as ``(1 / (T - s)**3) (2 T**2) + 2 alpha s``, the QP's
scores as quotients by the negated tolerances, ties of the enumeration to the first candidate).
Sums over the GP grid run in another order than the scripted matmuls, so u agrees with the
TorchScript step to round-off (held to <= 1e-9 N m along closed-loop rollouts by
tests/control/test_numba_step.py), not bit for bit.

This module imports numba; :mod:`ptsf_torch.control.numba_step` loads it lazily and owns the
parameters (read from an ExportedController's buffers) and the controller state.

Floats follow IEEE semantics as in torch (``error_model="numpy"``: a division by zero gives inf
or NaN, no exception).

Layout of the packed arguments (``numba_step.pack``):

- ``P`` float64: a1, a2, a3, g1, g2, ls0, ls1, s2, sqrt_beta, nu0, drift, rho, feas_tol,
  mult_tol, singular_tol, alpha (the blow-up's), then per window t0, T;
- ``F`` int64: has_gp, use_bound, has_scale, x1_input, has_oracle, has_offset, margin_on;
- ``ref (4, m)``: amplitude, frequency, phase, offset; ``kgains (2, m)``; ``normals (k, m)``,
  ``offsets (k,)``; GP ``axis0 (n0,)``, ``axis1 (n1,)``, ``Q0``, ``Q1``, ``D (n0, n1)``,
  ``alpha (R, m, n0, n1)``, ``prior``, ``gamma``, ``scale (R, m)``; oracle ``dS``, ``dC (m, m)``,
  ``dc (m,)``, ``doff (R or 1, m)``; QP ``lo``, ``hi (m,)``, ``Gbox (nb, m)``, ``hbox (nb,)``,
  ``index (C, m)``, ``usedf (C, m)``, ``pad (C, m, m)``, ``pen (Cr, k)``, ``at_min``,
  ``at_max (Cr, m)``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["window_step_kernel"]

_P_WINDOWS = 16  # first window's t0 in P


@njit(cache=True, error_model="numpy")
def _nanmax(a: float, b: float) -> float:
    """max propagating NaN (torch.maximum / amax)."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@njit(cache=True, error_model="numpy")
def _phi(s, T, alpha):
    ratio = T / (T - s)
    return ratio**2 + alpha * s**2


@njit(cache=True, error_model="numpy")
def _dphi(s, T, alpha):
    return (1.0 / (T - s) ** 3) * (2 * T**2) + 2 * alpha * s


@njit(cache=True, error_model="numpy")
def _nominal(t, x, ref, kgains, m, out):
    """u_nom of ExportedController._nominal: sum over orders of K_o (q_d^(o) - x_o)."""
    for j in range(m):
        acc = 0.0
        for order in range(2):
            arg = t * ref[1, j] + ref[2, j] + order * math.pi / 2
            target = ref[0, j] * ref[1, j] ** order * math.sin(arg)
            if order == 0:
                target = target + ref[3, j]
            err = target - x[order * m + j]
            acc = err * kgains[0, j] if order == 0 else acc + err * kgains[order, j]
        out[j] = acc


@njit(cache=True, error_model="numpy")
def _f_and_g(x, P, f, g):
    """f (2,), g (2, 2) of the two-link arm (ExportedController.f_and_g)."""
    a1, a2, a3, g1, g2 = P[0], P[1], P[2], P[3], P[4]
    q1, q2, dq1, dq2 = x[0], x[1], x[2], x[3]
    c2 = math.cos(q2)
    m12 = a3 + a2 * c2
    m11 = a1 + 2 * a2 * c2
    m22 = a3
    h = a2 * math.sin(q2)
    C0, C1 = -h * dq2 * (2 * dq1 + dq2), h * dq1 * dq1
    c12 = math.cos(q1 + q2)
    G0, G1 = g1 * math.cos(q1) + g2 * c12, g2 * c12
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    g[0, 0], g[0, 1], g[1, 0], g[1, 1] = (
        m22 * inv_det,
        -m12 * inv_det,
        -m12 * inv_det,
        m11 * inv_det,
    )
    w0, w1 = C0 + G0, C1 + G1
    f[0] = -(g[0, 0] * w0 + g[0, 1] * w1)
    f[1] = -(g[1, 0] * w0 + g[1, 1] * w1)


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "contract"})
def _dot(a, b):
    """sum_i a_i b_i, reassociated (SIMD): the GP mean's inner sums over the grid (round-off
    differs from the scripted matmul's order anyway, the parity is to <= 1e-9)."""
    acc = 0.0
    for i in range(a.shape[0]):
        acc += a[i] * b[i]
    return acc


@njit(cache=True, error_model="numpy")
def _gp(
    r,
    x,
    P,
    F,
    axis0,
    axis1,
    Q0,
    Q1,
    D,
    alpha,
    prior,
    gamma,
    scale,
    k0,
    k1,
    v0sq,
    v1sq,
    cols,
    mu,
    eta,
):
    """Kronecker GP mean mu (m,) and bound eta (m,) of run r (ExportedController.model)."""
    m = mu.shape[0]
    n0, n1 = axis0.shape[0], axis1.shape[0]
    x0, x1 = x[0], x[1]  # the first two inputs of either input map ("x1": q; "x": (q, dq))
    for a in range(n0):
        k0[a] = math.exp(-0.5 * ((x0 - axis0[a]) / P[5]) ** 2)
    for b in range(n1):
        k1[b] = math.exp(-0.5 * ((x1 - axis1[b]) / P[6]) ** 2)
    s2 = P[7]
    for j in range(m):
        acc = 0.0
        for a in range(n0):
            acc += _dot(alpha[r, j, a], k1) * k0[a]
        mu[j] = s2 * acc + prior[r, j]
    # (k_0 Q_0)^2, (k_1 Q_1)^2, then sum_d (sum_c v0_c D_cd) v1_d: the inner loops run along
    # contiguous rows with one accumulator per column (each sum in index order, vectorised)
    v0sq[:] = 0.0
    for a in range(n0):
        for c in range(n0):
            v0sq[c] += k0[a] * Q0[a, c]
    v1sq[:] = 0.0
    for b in range(n1):
        for d in range(n1):
            v1sq[d] += k1[b] * Q1[b, d]
    cols[:] = 0.0
    for c in range(n0):
        w = v0sq[c] * v0sq[c]
        for d in range(n1):
            cols[d] += w * D[c, d]
    quad = 0.0
    for d in range(n1):
        quad += cols[d] * (v1sq[d] * v1sq[d])
    var = max(s2 - s2**2 * quad, 0.0)
    for j in range(m):
        if F[1] == 0:
            eta[j] = 0.0
        elif F[2] == 1:
            eta[j] = scale[r, j] * math.sqrt(var) + gamma[r, j]
        else:
            eta[j] = P[8] * math.sqrt(var) + gamma[r, j]


@njit(cache=True, error_model="numpy")
def _oracle(r, x, F, dS, dC, dc, doff, mu, eta):
    """mu = d(x) of a SinusoidalUncertainty, eta = 0 (ExportedController.model, oracle)."""
    m = mu.shape[0]
    for i in range(m):
        acc = 0.0
        for j in range(m):
            acc += math.sin(x[j]) * dS[i, j]
        acc2 = 0.0
        for j in range(m):
            acc2 += math.cos(x[j]) * dC[i, j]
        d = acc + acc2 + dc[i]
        if F[5] == 1:
            d = d + doff[r if doff.shape[0] > 1 else 0, i]
        mu[i] = d
        eta[i] = 0.0


@njit(cache=True, error_model="numpy")
def _solve2(k00, k01, k11, r0, r1, singular_tol):
    """(x0, x1, valid) of the 2 x 2 symmetric system (qp_enumerate._spd_solve, s = 2)."""
    det = k00 * k11 - k01 * k01
    valid = det > singular_tol * k00 * k11
    den = det if valid else 1.0
    return (k11 * r0 - k01 * r1) / den, (k00 * r1 - k01 * r0) / den, valid


@njit(cache=True, error_model="numpy")
def _hard(G, h, u0, index, usedf, pad, feas_tol, mult_tol, singular_tol, u_out):
    """qp_enumerate.solve_hard for one problem, m = 2: u_out, certified."""
    rows = G.shape[0]
    best_score = math.inf
    b0 = b1 = 0.0
    for c in range(index.shape[0]):
        v0, v1, l0, l1, valid = _hard_candidate(G, h, u0, index, usedf, pad, singular_tol, c)
        primal = -math.inf
        for i in range(rows):
            resid = (v0 * G[i, 0] + v1 * G[i, 1]) - h[i]
            primal = _nanmax(primal, resid / (-feas_tol * (1.0 + abs(h[i]))))
        lmax = _nanmax(abs(l0), abs(l1))
        dual = _nanmax(l0 / (-mult_tol * (1.0 + lmax)), l1 / (-mult_tol * (1.0 + lmax)))
        score = _nanmax(_nanmax(primal, dual), 0.0)
        if not valid or score != score:
            score = math.inf
        if score < best_score:
            best_score, b0, b1 = score, v0, v1
    if best_score == math.inf:  # every candidate rejected: torch's argmin picks the first
        b0, b1, _, _, _ = _hard_candidate(G, h, u0, index, usedf, pad, singular_tol, 0)
    u_out[0], u_out[1] = b0, b1
    return best_score <= 1.0


@njit(cache=True, error_model="numpy")
def _hard_candidate(G, h, u0, index, usedf, pad, singular_tol, c):
    """Hard candidate c (the active pair index[c]): its u (v0, v1), multipliers (l0, l1) and
    whether its 2 x 2 system was solvable."""
    i0, i1 = index[c, 0], index[c, 1]
    w0, w1 = usedf[c, 0], usedf[c, 1]
    ga0, ga1 = G[i0, 0] * w0, G[i0, 1] * w0
    gb0, gb1 = G[i1, 0] * w1, G[i1, 1] * w1
    k00 = ga0 * ga0 + ga1 * ga1 + pad[c, 0, 0]
    k01 = ga0 * gb0 + ga1 * gb1 + pad[c, 0, 1]
    k11 = gb0 * gb0 + gb1 * gb1 + pad[c, 1, 1]
    d0 = (h[i0] - (G[i0, 0] * u0[0] + G[i0, 1] * u0[1])) * w0
    d1 = (h[i1] - (G[i1, 0] * u0[0] + G[i1, 1] * u0[1])) * w1
    l0, l1, valid = _solve2(k00, k01, k11, d0, d1, singular_tol)
    return u0[0] + l0 * ga0 + l1 * gb0, u0[1] + l0 * ga1 + l1 * gb1, l0, l1, valid


@njit(cache=True, error_model="numpy")
def _relaxed(A, b, u0, lo, hi, pen, at_min, at_max, rho, feas_tol, mult_tol, singular_tol, out):
    """qp_enumerate.solve_relaxed for one problem, m = 2: out (u), certified."""
    k = A.shape[0]
    lo_f0 = lo[0] if math.isfinite(lo[0]) else 0.0
    lo_f1 = lo[1] if math.isfinite(lo[1]) else 0.0
    hi_f0 = hi[0] if math.isfinite(hi[0]) else 0.0
    hi_f1 = hi[1] if math.isfinite(hi[1]) else 0.0
    best_score, first = math.inf, True
    for c in range(pen.shape[0]):
        f0 = 0.0 if (at_min[c, 0] or at_max[c, 0]) else 1.0
        f1 = 0.0 if (at_min[c, 1] or at_max[c, 1]) else 1.0
        v0 = (lo_f0 if at_min[c, 0] else 0.0) + (hi_f0 if at_max[c, 0] else 0.0)
        v1 = (lo_f1 if at_min[c, 1] else 0.0) + (hi_f1 if at_max[c, 1] else 0.0)
        o00 = o01 = o11 = 0.0
        r0 = r1 = 0.0
        for i in range(k):
            p = 1.0 if pen[c, i] else 0.0
            o00 += p * (A[i, 0] * A[i, 0])
            o01 += p * (A[i, 0] * A[i, 1])
            o11 += p * (A[i, 1] * A[i, 1])
            r0 += p * (A[i, 0] * b[i])
            r1 += p * (A[i, 1] * b[i])
        M00, M01, M11 = 1.0 + rho * o00, 0.0 + rho * o01, 1.0 + rho * o11
        rh0, rh1 = u0[0] + rho * r0, u0[1] + rho * r1
        mf00 = M00 * f0 * f0 + 1.0 * (1.0 - f0)
        mf01 = M01 * f0 * f1
        mf11 = M11 * f1 * f1 + 1.0 * (1.0 - f1)
        rf0 = (rh0 - (M00 * v0 + M01 * v1)) * f0 + v0
        rf1 = (rh1 - (M01 * v0 + M11 * v1)) * f1 + v1
        w0, w1, _ = _solve2(mf00, mf01, mf11, rf0, rf1, singular_tol)
        row_viol = -math.inf
        p0 = p1 = 0.0
        for i in range(k):
            s = b[i] - (w0 * A[i, 0] + w1 * A[i, 1])
            tol_f = feas_tol * (1.0 + abs(b[i]))
            viol = max(-s, 0.0) if pen[c, i] else max(s, 0.0)
            if s != s:
                viol = math.nan
            row_viol = _nanmax(row_viol, viol / tol_f)
            p = 1.0 if pen[c, i] else 0.0
            p0 += (s * p) * A[i, 0]
            p1 += (s * p) * A[i, 1]
        pull0, pull1 = 2.0 * (w0 - u0[0]), 2.0 * (w1 - u0[1])
        push0, push1 = 2.0 * rho * p0, 2.0 * rho * p1
        gr0, gr1 = pull0 - push0, pull1 - push1
        g_tol = mult_tol * (1.0 + _nanmax(abs(pull0), abs(pull1)) + _nanmax(abs(push0), abs(push1)))
        bv0 = (max(-gr0, 0.0) if at_min[c, 0] else 0.0) + (max(gr0, 0.0) if at_max[c, 0] else 0.0)
        bv1 = (max(-gr1, 0.0) if at_min[c, 1] else 0.0) + (max(gr1, 0.0) if at_max[c, 1] else 0.0)
        ob0 = (max(lo[0] - w0, 0.0) + max(w0 - hi[0], 0.0)) * f0
        ob1 = (max(lo[1] - w1, 0.0) + max(w1 - hi[1], 0.0)) * f1
        bt0 = feas_tol * (1.0 + abs(lo_f0) + abs(hi_f0))
        bt1 = feas_tol * (1.0 + abs(lo_f1) + abs(hi_f1))
        score = _nanmax(
            row_viol, _nanmax(_nanmax(bv0 / g_tol, bv1 / g_tol), _nanmax(ob0 / bt0, ob1 / bt1))
        )
        if not math.isfinite(score):
            score = math.inf
        if first or score < best_score:
            best_score, first = score, False
            out[0], out[1] = w0, w1
    return best_score <= 1.0


@njit(cache=True, error_model="numpy")
def _qp(A, b, u0, lo, hi, Gbox, hbox, index, usedf, pad, pen, at_min, at_max, P, G, h, u, An, bn):
    """EnumeratedQP.forward for one problem (m = 2) up to the slack: writes u, the normalised
    rows An, bn and the stacked G, h; returns (ok: certified hard solution of a finite problem,
    failed: non-finite problem or no certified relaxed candidate)."""
    k, nb = A.shape[0], Gbox.shape[0]
    finite = math.isfinite(u0[0]) and math.isfinite(u0[1])
    for i in range(k):
        finite = finite and math.isfinite(A[i, 0]) and math.isfinite(A[i, 1])
        finite = finite and math.isfinite(b[i])
    for i in range(k):
        nrm = max(math.sqrt(A[i, 0] * A[i, 0] + A[i, 1] * A[i, 1]), 1e-12)
        An[i, 0], An[i, 1], bn[i] = A[i, 0] / nrm, A[i, 1] / nrm, b[i] / nrm
        G[i, 0], G[i, 1], h[i] = An[i, 0], An[i, 1], bn[i]
    for i in range(nb):
        G[k + i, 0], G[k + i, 1], h[k + i] = Gbox[i, 0], Gbox[i, 1], hbox[i]
    ok = _hard(G, h, u0, index, usedf, pad, P[12], P[13], P[14], u)
    failed = not finite
    if not ok:
        ok_r = _relaxed(An, bn, u0, lo, hi, pen, at_min, at_max, P[11], P[12], P[13], P[14], u)
        failed = failed or not ok_r
    return ok and finite, failed


@njit(cache=True, error_model="numpy")
def window_step_kernel(
    t, win, x, P, F, ref, kgains, normals, offsets,
    axis0, axis1, Q0, Q1, D, alpha, prior, gamma, scale,
    dS, dC, dc, doff,
    lo, hi, Gbox, hbox, index, usedf, pad, pen, at_min, at_max,
    c1, c2, s_cap, A_last, b_last, u_last, use_last, u_fallback, guard,
    u, slack, infeasible, failed, h1, eta, u_nom,
):  # fmt: skip
    """One in-window step for every row of ``x (R, 4)`` at time ``t`` in window ``win``:
    writes u, slack ``(R, k)``, infeasible, failed ``(R,)``, h1 ``(R, k)``, eta, u_nom
    ``(R, m)``; updates the margin history A_last, b_last, u_last in place (drift > 0).
    ``guard``: the artefact's fallback (ExportedController._fallback) after the step: a row
    with a non-finite x or u, or a failed QP, is failed with ``u_fallback``, slack NaN and
    infeasible; without it the library's convention (failed rows u = NaN)."""
    R, m, k = x.shape[0], kgains.shape[1], normals.shape[0]
    t0, T, alpha_b = P[_P_WINDOWS + 2 * win], P[_P_WINDOWS + 2 * win + 1], P[15]
    nu0, drift = P[9], P[10]
    f, g = np.empty(m), np.empty((m, m))
    mu, k0, k1 = np.empty(m), np.empty(axis0.shape[0]), np.empty(axis1.shape[0])
    v0s, v1s, bq = np.empty(axis0.shape[0]), np.empty(axis1.shape[0]), np.empty(normals.shape[0])
    cols = np.empty(axis1.shape[0])
    A, b, Jdq = np.empty((k, m)), np.empty(k), np.empty(k)
    rows = k + Gbox.shape[0]
    G, h, An, bn = np.empty((rows, m)), np.empty(rows), np.empty((k, m)), np.empty(k)
    s = t - t0
    for r in range(R):
        xr = x[r]
        _nominal(t, xr, ref, kgains, m, u_nom[r])
        _f_and_g(xr, P, f, g)
        if F[0] == 1:
            _gp(r, xr, P, F, axis0, axis1, Q0, Q1, D, alpha, prior, gamma, scale, k0, k1, v0s, v1s, cols, mu,
                eta[r])  # fmt: skip
        elif F[4] == 1:
            _oracle(r, xr, F, dS, dC, dc, doff, mu, eta[r])
        else:
            mu[:] = 0.0
            eta[r, :] = 0.0
        _constraint(r, s, xr, T, alpha_b, normals, offsets, c1, c2, s_cap, f, g, mu, eta[r], F,
                    A, b, Jdq, h1[r])  # fmt: skip
        for i in range(k):
            nu = nu0
            if F[6] == 1 and drift > 0 and use_last:
                then = (A_last[r, i, 0] * u_last[r, 0] + A_last[r, i, 1] * u_last[r, 1]) - b_last[
                    r, i
                ]
                now = (A[i, 0] * u_last[r, 0] + A[i, 1] * u_last[r, 1]) - b[i]
                nu = nu + drift * max(then - now, 0.0)
            bq[i] = b[i] + nu if F[6] == 1 else b[i]
        ok, bad = _qp(A, bq, u_nom[r], lo, hi, Gbox, hbox, index, usedf, pad, pen, at_min, at_max,
                      P, G, h, u[r], An, bn)  # fmt: skip
        if bad:
            u[r, 0] = u[r, 1] = math.nan
        for i in range(k):
            if ok:
                slack[r, i] = 0.0
            else:
                nrm = max(math.sqrt(A[i, 0] * A[i, 0] + A[i, 1] * A[i, 1]), 1e-12)
                resid = bn[i] - (An[i, 0] * u[r, 0] + An[i, 1] * u[r, 1])
                slack[r, i] = max(resid, 0.0) * nrm if resid == resid else math.nan
        infeasible[r], failed[r] = not ok, bad
        if F[6] == 1 and drift > 0:
            fin = math.isfinite(u[r, 0]) and math.isfinite(u[r, 1])
            A_last[r] = A
            b_last[r] = b
            u_last[r, 0] = u[r, 0] if fin else 0.0
            u_last[r, 1] = u[r, 1] if fin else 0.0
        if guard:
            _guard(r, x, u, slack, infeasible, failed, u_fallback)


@njit(cache=True, error_model="numpy")
def _guard(r, x, u, slack, infeasible, failed, u_fallback):
    """ExportedController._fallback for row r."""
    bad = failed[r]
    for j in range(x.shape[1]):
        bad = bad or not math.isfinite(x[r, j])
    for j in range(u.shape[1]):
        bad = bad or not math.isfinite(u[r, j])
    if bad:
        u[r, :] = u_fallback
        slack[r, :] = math.nan
        infeasible[r], failed[r] = True, True


@njit(cache=True, error_model="numpy")
def _constraint(r, s, x, T, alpha, normals, offsets, c1, c2, s_cap, f, g, mu, eta, F,
                A, b, Jdq, h1):  # fmt: skip
    """A (k, m), b (k,) of eq. (14), n = 2 (ExportedController.constraint), and h1 (k,)."""
    k, m = normals.shape[0], normals.shape[1]
    drift0 = f[0] + mu[0] if (F[0] == 1 or F[4] == 1) else f[0]
    drift1 = f[1] + mu[1] if (F[0] == 1 or F[4] == 1) else f[1]
    for i in range(k):
        n0, n1 = normals[i, 0], normals[i, 1]
        h1[i] = (x[0] * n0 + x[1] * n1) + offsets[i]
        Jdq[i] = n0 * x[m] + n1 * x[m + 1]
        cap = s_cap[r, i]
        s_eff = min(s, cap)
        dp = 0.0 if s >= cap else _dphi(s_eff, T, alpha)
        p = _phi(s_eff, T, alpha)
        a, c = c1[r, i], c2[r, i]
        h_n = Jdq[i] + a * p * h1[i]
        Lh = (0.0 + a * dp * h1[i]) + a * p * Jdq[i]
        known = Lh + (c * p) * h_n + (n0 * drift0 + n1 * drift1)
        if F[1] == 1:
            known = known - (abs(n0) * eta[0] + abs(n1) * eta[1])
        b[i] = -known
        A[i, 0] = n0 * g[0, 0] + n1 * g[1, 0]
        A[i, 1] = n0 * g[0, 1] + n1 * g[1, 1]
