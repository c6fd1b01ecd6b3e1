"""Layer 6, study: a Monte Carlo study (setup, rollouts of every controller, results: metrics,
arrays, figures), fine-tuning and plots. No Hydra and no config keys here (app/).

``Study`` and ``Results`` are defined here (study.study); ``build(cfg)``, which turns a config
into a Study, belongs to the app layer (app.compose: config keys live there alone) and is
re-exported under this name on first use, the one sanctioned upward reference of the package
(tests/test_layers.py lists it):

    study = ptsf_torch.study.build(cfg)
    results = study.run("out/")
"""

from ptsf_torch.study.study import LearnedGP, OutputOptions, QualityOptions, Results, Study

__all__ = ["LearnedGP", "OutputOptions", "QualityOptions", "Results", "Study", "build"]


def __getattr__(name: str):
    """``build`` (app.compose.build) on first use."""
    if name == "build":
        from ptsf_torch.app.compose import build

        return build
    raise AttributeError(f"module 'ptsf_torch.study' has no attribute {name!r}")
