# @package _global_
# Closed-loop fine-tuning of the kernel hyperparameters (issue 5): start from the marginal-
# likelihood fit, tune on training seeds, evaluate on held-out seeds before and after.
experiment_name: two_link_finetune
gp:
  optimize: true
  iterations: 20
finetune:
  enabled: true
  trainable: [lengthscale, outputscale, noise]   # add c_last / alpha to tune the gains too
  epochs: 4
  lr: 0.05
  tbptt_steps: 300     # truncated back-propagation window [steps]; memory grows with it
  horizon: 1.2          # loss horizon [s]: window 1 + 0.2 s of window 2 (where the safety term acts)
  train_seed: 100
  train_runs: 4
  eval_seed: 200
  eval_runs: 4
  quality_points: 300
  weights:
    tracking: 1.0
    safety: 100.0
    safety_scale: 0.01
    slack: 10.0
    conservatism: 1.0e-4
