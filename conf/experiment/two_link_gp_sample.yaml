# @package _global_
# The two-link experiment with d drawn from the GP prior (uncertainty/gp_sample.yaml): the one
# setting in which Lemma 1's hypothesis holds, so the uniform bound coverage (gp.coverage in
# metrics.json) is a Monte Carlo estimate of Lemma 1's probability and must come out
# >= 1 - m delta = 0.98. The GP's kernel hyperparameters are fixed (gp.optimize=false, the
# kernel group's) and its prior mean is the family's mean c, fixed (not estimated from the data).
defaults:
  - override /uncertainty: gp_sample

experiment_name: two_link_gp_sample
gp:
  optimize: false
  mean:
    kind: constant
    estimate: fixed
    value: [0.0, 30.0]
