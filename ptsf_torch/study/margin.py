"""The sampled-data margin of a study: the bound of safety.sampled_data.margin_bound, used as
the QP's margin before the rollouts (``safety.sampled_data.kind=bound``) or reported next to the
estimate in use (``kind=estimate``), and the ``sampled_data_margin`` entry of metrics.json.

The bound needs a state and input box. Positions: the GP's input box (the data box), else the
visited positions. ``velocity_bound`` / ``input_bound`` (per joint): the user's; null: for
``kind=estimate`` the largest |dq_j|, |u_j| the filters visited (an a-posteriori bound: it holds
for these runs, which stayed in that box), for ``kind=bound`` the QP's u_max for the input and
an error for the velocity (a margin used in the QP must be fixed before the runs).
"""

from __future__ import annotations

import torch

from ptsf_torch.control.models import GPModel
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import LIPSCHITZ_SAFETY_FACTOR
from ptsf_torch.safety.sampled_data import MARGIN_KINDS, margin_bound

__all__ = ["prepare_margin", "margin_report", "margin_lines", "note_visited"]


def _options(setup) -> dict:
    opts = dict(setup.sampled_data_bound or {})
    kind = opts.get("kind") or "estimate"
    if kind not in MARGIN_KINDS:
        raise ConfigError(
            expected("safety.sampled_data.kind", f"one of {list(MARGIN_KINDS)}", kind)
        )
    opts["kind"] = kind
    return opts


def _bound(setup, velocity, inputs) -> dict:
    model = None
    if setup.gp is not None and setup.bound is not None:
        model = GPModel(setup.gp, setup.bound, setup.input_map)
    if setup.gp is not None and setup.input_map is not None and setup.input_map.kind == "x1":
        box = setup.gp.data.box
    else:
        box = None
    if box is None:
        raise ConfigError(
            expected(
                "safety.sampled_data.kind",
                "'estimate' without a GP on the joint positions",
                "bound",
            )
        )
    return margin_bound(
        barrier=setup.barrier,
        system=setup.system,
        model=model,
        d_true=setup.d_true,
        position_box=box,
        velocity_bound=velocity,
        input_bound=inputs,
        dt=setup.cap.effective_dt(setup.dt) if setup.cap is not None else setup.dt,
        kappa=setup.kappa if setup.cap is None else setup.cap.kappa,
        runs=setup.x0.shape[0],
        safety_factor=LIPSCHITZ_SAFETY_FACTOR,
    )


def prepare_margin(setup) -> dict | None:
    """For ``kind=bound``: compute the bound and make it the filters' margin (a constant, drift
    factor 0: exportable as such, control.export); returns it, or None for ``kind=estimate``."""
    opts = _options(setup)
    if opts["kind"] != "bound":
        return None
    velocity = opts.get("velocity_bound")
    if velocity is None:
        raise ConfigError(
            expected(
                "safety.sampled_data.velocity_bound",
                "a number > 0 or one per joint with kind=bound (the state box of the bound)",
                None,
            )
        )
    inputs = opts.get("input_bound")
    if inputs is None:
        inputs = setup.qp_kwargs.get("u_max")
    if inputs is None:
        raise ConfigError(
            expected(
                "safety.sampled_data.input_bound",
                "a number > 0 or one per joint with kind=bound (or qp.u_max)",
                None,
            )
        )
    result = _bound(setup, velocity, [abs(float(v)) for v in _listed(inputs)])
    setup.sampled_data = {"constant": result["value"], "drift_factor": 0.0}
    return result


def _listed(value) -> list:
    return list(value) if isinstance(value, list | tuple) else [value]


def margin_report(setup, bound: dict | None) -> dict:
    """metrics.json ``sampled_data_margin``: the margin in use (kind, value), the bound's value
    (psi and h units) and how it was derived (``bound``: prepare_margin's, else computed now
    from the visited box when the user gave none)."""
    opts = _options(setup)
    sd = setup.sampled_data or {}
    K = (setup.cap.kappa if setup.cap is not None else setup.kappa) / (
        setup.cap.effective_dt(setup.dt) if setup.cap is not None else setup.dt
    )
    constant = float(sd.get("constant", 0.0) or 0.0)
    out = {
        "kind": opts["kind"],
        "value": constant,
        "drift_factor": float(sd.get("drift_factor", 0.0) or 0.0),
        "value_h_units": constant / K**2,
    }
    if bound is None:
        try:
            bound = _a_posteriori(setup, opts)
        except ConfigError as err:
            out["bound_value"] = None
            out["bound_note"] = str(err)
            return out
    out["bound_value"] = bound["value"]
    out["bound_h_units"] = bound["h_units"]
    out["bound"] = bound
    if opts["kind"] == "estimate":
        out["note"] = (
            "the margin in use is an estimate (constant + drift_factor x last fall); "
            "bound_value is the bound on the fall over one hold interval for the box below"
        )
    return out


def note_visited(visited: dict, rollout, m: int) -> None:
    """Fold a filter's rollout (one batch) into the per-joint maxima of |dq| and |u|
    (``visited``: keys ``dq``, ``u``, each a list of m numbers; non-finite entries skipped)."""
    for key, values in (("dq", rollout.x[..., m : 2 * m]), ("u", rollout.u)):
        flat = values.detach().reshape(-1, m).abs()
        flat = torch.where(torch.isfinite(flat), flat, torch.zeros_like(flat))
        now = flat.amax(0).to(torch.float64).cpu()
        old = visited.get(key)
        visited[key] = (now if old is None else torch.maximum(torch.as_tensor(old), now)).tolist()


def _a_posteriori(setup, opts) -> dict:
    """The bound for the box the filters visited (velocity and input bounds not given)."""
    velocity, inputs = opts.get("velocity_bound"), opts.get("input_bound")
    if (velocity is None or inputs is None) and not setup.visited:
        raise ConfigError(expected("controllers", "a filter for the visited box", None))
    if velocity is None:
        velocity = [max(v, 1e-9) for v in setup.visited["dq"]]
    if inputs is None:
        inputs = [max(v, 1e-9) for v in setup.visited["u"]]
    result = _bound(setup, velocity, inputs)
    result["box_source"] = "visited by the filters (a posteriori)"
    return result


def margin_lines(report: dict | None) -> list[str]:
    """The console's line on the sampled-data margin: the kind in use (estimate or bound), its
    value in psi and h units, and the bound's value."""
    if not report or not (report.get("value") or report.get("drift_factor")):
        return []
    kind = report["kind"]
    text = f"sampled-data margin ({kind}): nu = {report['value']:.3g} (h units {report['value_h_units']:.2g})"
    if kind == "estimate" and report.get("drift_factor"):
        text += f" + {report['drift_factor']:g} x last fall"
    if kind == "estimate" and report.get("bound_value") is not None:
        text += (
            f"; bound on the fall for the visited box {report['bound_value']:.3g}"
            f" (h units {report['bound_h_units']:.2g})"
        )
    return [text]
