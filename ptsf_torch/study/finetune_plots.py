"""Figures of the fine-tuning experiment (ptsf_torch.app.finetune_run):

- ``finetune_excess``: the mean excess over the oracle per epoch, training runs (the loss, from
  the cached window-start states) and held-out runs (every ``eval_every`` epochs, at the
  training scale), with the final held-out values of the GPs (recalibrated scale);
- ``finetune_eta``: eta_j(x(t)) of each GP along one held-out trajectory (run 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from ptsf_torch.study.plots import plt, save_figure

__all__ = ["excess_figure", "eta_figure"]

_LABELS = {
    "paper": "paper (fixed, Lemma 1)",
    "ml": "marginal likelihood (Lemma 1)",
    "ml_recalibrated": "marginal likelihood, recalibrated",
    "finetuned": "fine-tuned, recalibrated",
}


def excess_figure(result: dict, out_dir: Path, formats: Sequence[str]) -> list[str]:
    """Excess per epoch (train, held-out) and the final held-out excess of each GP."""
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    train = result["excess_per_epoch"]["train"]
    ax.plot(range(len(train)), train, "o-", ms=3, label="training runs (loss)")
    held = result["excess_per_epoch"]["held_out"]
    if held:
        ax.plot(*zip(*held), "s--", ms=4, label="held-out runs (training scale)")
    h = result["held_out"]
    for key, color in (("before", "tab:gray"), ("after", "tab:green")):
        ax.axhline(h[key]["excess_over_oracle"], color=color, ls=":", label=f"held-out {key}")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("epoch")
    ax.set_ylabel("excess over the oracle")
    ax.legend(fontsize=7)
    return save_figure(fig, out_dir, "finetune_excess", formats)


def eta_figure(
    etas: dict[str, torch.Tensor],
    *,
    dt: float,
    window: Sequence[float],
    out_dir: Path,
    formats: Sequence[str],
    run: int = 0,
) -> list[str]:
    """eta_j along held-out run ``run`` for every GP in ``etas`` (name -> ``(R, T, m)``)."""
    names = [n for n in _LABELS if n in etas]
    m = etas[names[0]].shape[-1]
    fig, axes = plt.subplots(m, 1, figsize=(5.5, 2.2 * m), sharex=True, squeeze=False)
    for name in names:
        eta = etas[name][run].cpu()
        t = torch.arange(eta.shape[0], dtype=torch.float64) * dt
        for j in range(m):
            axes[j, 0].plot(t, eta[:, j], lw=1.1, label=_LABELS[name])
    for j in range(m):
        axes[j, 0].axvspan(window[0], window[1], color="tab:orange", alpha=0.12, lw=0)
        axes[j, 0].set_ylabel(f"eta_{j + 1}")
        axes[j, 0].set_yscale("log")
    axes[-1, 0].set_xlabel("t [s] (shaded: loss window)")
    axes[0, 0].legend(fontsize=7)
    return save_figure(fig, out_dir, "finetune_eta", formats)
