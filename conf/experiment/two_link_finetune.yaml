# @package _global_
# Closed-loop fine-tuning of the kernel hyperparameters, measured as the excess
# over the oracle (ptsf_torch/study/finetune.py): cost of PTSGPC minus cost of the oracle (exact d,
# eta = 0) on the same run, over the loss window.
#
# Why this task (and not the paper's): in the paper's setting (900 grid points, reference far
# outside the safe set, alpha = 400) the kernel cannot move the outcome: the filter decides the
# tracking error, and eta enters the position only through eta / (c_1 c_2 phi^2), which the
# fast blow-up (alpha = 400) makes tiny within ~0.1 s of a window start. Measured on the 16
# held-out runs with the paper's fixed hyperparameters: excess 0.24% of the oracle's cost over
# [1.0, 1.3] s, 0.07% over [0, 3] s (README, fine-tuning section). Here the kernel decides:
# - sparse data: 64 uniform points per run on the paper's box [-2 pi, 2 pi]^2 (~0.4 points per
#   rad^2, a handful where the arm goes), so sigma along the trajectory is large and its shape
#   is set by the kernel;
# - a reference partly inside the safe set (amplitude 1 rad about q1 = pi/4): the oracle tracks
#   it where it is inside, so tracking error near the boundary is what the bound costs;
# - a slower blow-up (alpha = 40): the bound's margin eta / (c_1 c_2 phi^2) stays in the
#   position for ~0.3 s after the window-2 start, where the loss window is.
experiment_name: two_link_finetune
data:
  num_points: 64
  sampling: uniform
reference:
  amplitude: [1.0, 1.0]
  offset: [0.7853981633974483, 0.0]
safety:
  alpha: 40.0
gp:
  optimize: true
  iterations: 50
  variance_mode: cached  # W = L^-1 once: the posterior variance by products (N = 64)
bound:
  check_resolution: 101   # uniform check / calibration scores: 101^2 points of the box
                          # (spacing 0.13 rad, < 0.1 of the lengthscales found)
output:
  formats: [png]
finetune:
  enabled: true
  trainable: [lengthscale, outputscale]   # noise: the known data noise (add noise, c_last, alpha to tune them too)
  epochs: 14
  lr: 0.3
  lr_decay: 0.85        # learning rate x 0.85 per epoch; the parameters of the lowest training
                        # excess are kept
  tbptt_steps: 100      # truncated back-propagation piece [steps] within the loss window
  loss_window: [1.0, 1.3]  # [s]: the 0.3 s after the window-2 start, where the bound acts
  scale: calibrated     # calibrated: the bound in the loop uses the training runs' conformal
                        # scale, differentiated (what recalibration keeps) | lemma1: sqrt(beta)
  scale_resolution: 41  # grid points per input dim for that scale during tuning
  eval_every: 6         # held-out excess (and the cached window-start states) every k epochs
  ablations: true       # also the ml fit recalibrated on the calibration runs (what calibration
                        # alone gives)
  train_seed: 100
  train_runs: 16
  eval_seed: 200
  eval_runs: 16
  calibration_seed: 300
  calibration_runs: 60   # split conformal needs >= 1/(m delta) - 1 = 49 runs
  weights:              # cost = time average over the loss window of
    tracking: 1.0       # ||q - q_d||^2
    slack: 1.0          # ||QP slack||^2 (infeasible steps)
    safety: 100.0       # sum_i max(0, -h_i) (strict: any h < 0), from the end of window 1 on
