# `python -m ptsf_torch.train --help`: the main keys with one line each (the full composed
# config: --cfg job). Selected in config.yaml (override hydra/help: ptsf).
app_name: python -m ptsf_torch.train

header: |
  ${hydra.help.app_name}: learning-based prescribed-time safety (GP + CBF), Monte Carlo studies.
  Usage: ${hydra.help.app_name} [+experiment=NAME] [key=value ...]   (-m: a sweep)

footer: |
  Examples:
    ${hydra.help.app_name} +experiment=two_link                 the paper's study (100 runs)
    ${hydra.help.app_name} +experiment=two_link runs=10 seed=3 kernel=matern52
    ${hydra.help.app_name} -m +experiment=sensitivity_alpha     a sweep (multirun/)
  The whole composed config: --cfg job. Hydra's own options: --hydra-help. README: "Quick start".

template: |
  ${hydra.help.header}
  == Config groups (group=option) ==
  $APP_CONFIG_GROUPS

  == Main keys ==
  experiment       +experiment=NAME: a study from conf/experiment/ (two_link, iiwa7, panda, ...)
  runs, seed       Monte Carlo runs (R) and the seed of every random stream
  device, dtype    torch device (cpu, cuda) and dtype (float64: GP, bound and QP need it)
  threads          torch intra-op threads (null: torch's default)
  robot            the system: robot=two_link | planar3 | iiwa7 | panda | your _target_ node
  uncertainty      the unknown d(x) (uncertainty.model) and its per-run offsets (offset_width)
  reference        q_d(t) = A sin(w t + phase) + offset
  nominal          the nominal law: nominal=linear_feedback (kp, kd | gains) | cascaded_pd
  barrier          the safe set h(q) >= 0: barrier=paper_joint | joint_box | your _target_
  controllers      the compared controllers (controllers.NAME=null drops one)
  sim              dt, horizon, method (rk4 | euler), batch_size (runs per batch), on_fault,
                   workers (processes simulating the controllers at once; null: one per core)
  data             GP measurements: num_points, sampling (grid | uniform), noise_std, input
  kernel, gp       kernel=rbf | matern32 | matern52 | rq; gp.optimize (marginal likelihood), gp.mean,
                   gp.model (exact | sgpr: sparse, inducing_points, fit_points, conformal
                   calibration_points)
  bound            error bound: kind (lederer | rkhs), delta (1 - m delta), tau, check_resolution
  safety           windows [{t0, duration}], alpha (blow-up), kappa, gains (kind: feasible |
                   theorem1 | fixed), cap (phi under sampling), sampled_data (hold margin)
  qp               solver (MOREAU | DIFFCP), u_min/u_max (or robot.torque_limits=urdf), slack
  metrics, health  tol (tolerant rate), fine_substeps (between-samples check); on_failure
  output           save_arrays, figures, formats, plot_runs, animation, array_dtype
  finetune         closed-loop kernel fine-tuning (+experiment=two_link_finetune)

  ${hydra.help.footer}
