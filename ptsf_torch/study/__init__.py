"""Layer 6, study: a Monte Carlo study (setup, rollouts of every controller, results: metrics,
arrays, figures), fine-tuning and plots. No Hydra and no config keys here (app/)."""
