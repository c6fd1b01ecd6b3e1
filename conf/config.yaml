# ptsf_torch default configuration: the paper's two-link experiment (section IV).
# Compose with e.g. `python -m ptsf_torch.train +experiment=two_link runs=10 seed=1`.
defaults:
  - robot: two_link
  - uncertainty: paper
  - kernel: rbf
  - barrier: paper_joint
  - nominal: linear_feedback
  - controller@controllers.nominal: nominal
  - controller@controllers.ptsc: ptsc
  - controller@controllers.ptsgpc: ptsgpc
  - controller@controllers.oracle: oracle
  - override hydra/help: ptsf
  - _self_

experiment_name: default
seed: 0
runs: 100            # Monte Carlo runs, simulated together as one batch
device: cpu          # any torch device, e.g. cuda
dtype: float64       # float64 recommended for GP, bound, chain and QP math
threads: 1           # torch intra-op threads (null: torch's default). The loop's tensors are small:
                     # threads gain nothing there, and on a loaded 2-core machine small batched
                     # solves took ~12 ms with 2 threads vs ~15 us with 1 (measured)
progress: true       # progress bars
skip_finished: true  # skip a job whose output dir holds metrics.json of the same config (re-run sweeps)

sim:
  dt: 0.001          # integration step = control period [s]
  horizon: 3.0       # [s]
  method: rk4        # rk4 | euler
  batch_size: null   # simulate the runs in chunks of this many (bounded memory); null: one batch
  on_fault: raise    # raise | isolate: a run turning non-finite stops the study, or is frozen and reported
  fused_step: true   # filters the fused step can hold (control/fused.py: two-link, Kronecker GP, no
                     # model or the oracle's d) run their in-window steps as one TorchScript call,
                     # and the plant too where the robot or d offers one (dynamics.systems.plant_for:
                     # the two-link arm with a sinusoidal d; the panda's payload plant in the
                     # between-samples re-check): the same states, u and diagnostics bit for bit
                     # (the panda re-check to ~1e-13), faster; false: the Python step and Plant
  step_backend: torchscript  # the fused step's in-window kernel: torchscript (the exported module, bit
                     # for bit the library's) | numba (control/numba_step.py, ~30x faster at R = 1,
                     # equal to round-off, <= 1e-9 N m; needs the [fast] extra, else torchscript
                     # with a warning)
  workers: null      # processes simulating the controllers at once (forked, core/parallel.py): null
                     # one per core over `threads` (2 here), 1: one after another; the same results
                     # bit for bit; each worker's rollouts are copied back here. Not with
                     # sim.batch_size (its streamed batches run in this process, bounded memory)

initial_state:
  randomize: true    # q(0) ~ U[q_d(0) - spread, q_d(0)], zero velocity; false: x(0) = [q_d(0), 0]
  spread: 1.0

reference:           # q_d,j(t) = amplitude_j sin(frequency_j t + phase_j) + offset_j
  _target_: ptsf_torch.control.reference.SinusoidalReference
  amplitude: [3.141592653589793, 3.141592653589793]
  frequency: [1.0, 1.0]
  phase: [0.7853981633974483, -0.7853981633974483]
  offset: [1.5707963267948966, 0.0]

# nominal: the config group conf/nominal/ (linear_feedback: the paper's PD; cascaded_pd)

data:
  source: function   # function (y = d(x) + eps from the uncertainty's formula) | logs (y estimated
                     # from logged trajectories (t, q, dq, u): data.path, docs/logs.md)
  path: null         # logs: a .npz / .csv file, a folder of them or a list of files; a relative
                     # path is taken from the folder the command was started in
  num_points: 900    # 30 x 30 grid; logs: measurements selected from the logs' samples
  sampling: grid     # grid | uniform (data.source=function)
  box: null          # GP input domain [[lo, hi], ...]; null: a URDF robot's joint limits, else [-2 pi, 2 pi]
                     # (logs: null is the bounding box of the selected GP inputs)
  noise_std: 0.01    # measurement noise std per output; logs: null estimates it from the logs
                     # (metrics.json data_source records the estimate with either)
  input: x1          # x1 (joint positions) | state
  selection: random  # logs: random (uniform without replacement, seeded) | farthest (farthest-point
                     # in the GP input space: even coverage, not i.i.d.; not with gp.model=sgpr)
  acceleration:      # logs: qdd from dq by a Savitzky-Golay derivative per segment (learning/log_data.py)
    method: savgol
    window: 31       # odd number of samples; the first and last window // 2 of a segment are dropped
    order: 3         # polynomial order (1 <= order < window): exact for dq of degree <= order
    gap_factor: 3.0  # a sample spacing > gap_factor x the median spacing splits a segment

gp:
  model: exact       # exact (Lemma 1 bound; Kronecker algebra on a grid) | sgpr (sparse, for large
                     # scattered data: data.sampling=uniform; split-conformal bound, learning/sparse.py)
  inducing_points: 512    # sgpr: M inducing inputs per run (a seeded subset of the data)
  calibration_points: 1000  # sgpr: measurements per run held out for the conformal bound
  fit_points: null   # sgpr: gp.optimize fits the hyperparameters on a seeded subsample of this
                     # many points per run (O(fit_points M^2) per step); null: all of them
  optimize: false    # false: the paper's fixed hyperparameters (kernel group)
  iterations: 100
  lr: 0.05
  optimizer: adam    # adam | lbfgs
  learn_noise: false
  noise_std: null    # null: the known data noise std
  variance_mode: exact   # exact | cached
  cache_dir: null    # e.g. ~/.cache/ptsf_torch/gp: the GP of the same data, config and code
  mean:              # prior mean m(x) of each GP (learning/means.py)
    kind: constant   # zero (the paper; Lemma 1 then needs d itself to be a GP(0, k) sample, which
                     # fails for the paper's d with its constant 30 + offset: uniform coverage 0.11)
                     # | constant (Lemma 1 for d - c) | function (a user function of the GP input)
    estimate: ml     # constant mean: ml (marginal likelihood, closed form) | data_mean | fixed
    value: null      # constant mean with estimate=fixed: a number or one per output
    function: null   # kind=function: a node with _target_ building a callable (R, ..., d_in) -> (R, ..., m)

bound:
  delta: 0.01        # in (0, 1/m)
  tau: 1.0e-10
  safety_factor: 2.0 # on the estimated Lipschitz constant of d
  kind: lederer      # lederer (Lemma 1: d - m a GP sample) | rkhs (||d - m||_k <= rkhs_norm, Fiedler et al. 2021)
  rkhs_norm: null    # kind=rkhs: the RKHS norm bound B (> 0, or one per output)
  noise_bound: null  # kind=rkhs: R of R-sub-Gaussian noise; null: the data noise std
  eta_scale: 1.0     # eta multiplied by this (> 0): a conservatism measurement (sensitivity_eta_scale);
                     # only 1.0 (or more) is the bound of bound.kind
  test_points: 500   # held-out points per run for RMSE and the pooled pointwise coverage
  check_resolution: 301  # uniform bound check: grid points per GP input dimension (d_in <= 3)
  check_points: 65536    # uniform bound check: scrambled Sobol points for d_in > 3 (a spot
                         # check: metrics give the fraction of the box within one lengthscale)
  certified_bound:       # d_in <= 3: the worst |d - mu|/eta bracketed (learning/ratio_bound.py):
    enabled: true        # lower = attained (grid, refinement, multi-start L-BFGS-B), upper =
                         # certified (grid + cell bound from kernel and d curvature constants);
                         # a run covers when its upper bound is <= 1
    rtol: null           # null: refine only cells whose bound exceeds 1 (decides coverage, cheap;
                         # upper is valid, maybe loose); a number (e.g. 0.25): refine to the
                         # attained worst ratio x (1 + rtol), a tight bracket (~20x the time)
    max_points: 2000000  # evaluated points beyond which cells keep their (looser) bound

safety:
  # prescribed-time windows [t0, t0 + duration) (also accepted: [t0, duration] pairs; [1, 3] is
  # the interval [1, 4), which the 3 s horizon cuts: Definition 2 cannot be checked there)
  windows: [{t0: 0.0, duration: 1.0}, {t0: 1.0, duration: 3.0}]
  alpha: 400.0
  kappa: 0.5         # relative cap: phi is frozen once c*phi >= kappa/dt (sampled-loop stability);
                     # in window 2 that is from s = 1.12 s of 3 s on for c = 1 (cap_active_from_s)
  cap:               # how phi is frozen under sampling (safety/blowup.py PhiCap)
    kind: relative   # relative (kappa above) | absolute (phi_max, dphi_max: the authors' prototype)
    phi_max: 6000.0  # absolute cap on phi
    dphi_max: 6000.0 # absolute cap on dphi
    substeps: 1      # relative only: control updates per dt once the nominal-rate cap is reached
                     # (the cap then moves to kappa * substeps / dt, closer to T_pre)
  sampled_data:      # margin nu on the last chain link, A u >= b + nu (safety/sampled_data.py)
    constant: 0.1    # nu_0 >= 0: a user-derived bound on the fall of the link over one hold interval
                     # [units of the link, rad/s^2 for joint barriers]; 0.1 >> the round-off dips
    drift_factor: 1.0  # kappa_d >= 0: nu += kappa_d * (fall of the link over the last hold interval,
                     # measured); >= 2 fed back through u and destabilised the loop (measured)
                     # both 0: the paper's filter (two_link_paper_literal)
    kind: estimate   # estimate (constant + drift_factor above) | bound: the margin is nu from a bound
                     # on the link's fall over one hold interval (safety/sampled_data.py margin_bound:
                     # n = 2, barriers linear in q), a constant, drift factor 0. metrics.json
                     # sampled_data_margin reports the margin in use and the bound either way
    velocity_bound: null  # |dq_j| <= this on the bound's state box; null: the visited maximum (estimate
                     # only: an a-posteriori bound for these runs)
    input_bound: null     # |u_j| <= this; null: qp.u_max, else the visited maximum (estimate only)
  gains:
    c_last: 1.0      # c_n > 0
    floor: 1.0       # c_i >= floor (i < n), chosen per window from the state (Theorem 1)
    margin: 0.1
    ceiling: null     # null: kappa / dt
    fixed: null      # or a list of constant c_1..c_{n-1}
    kind: feasible   # theorem1 (the rule above, from the state) | feasible (keep the rule's c_1 where
                     # the window-start QP has a solution with feasibility_margin, else raise it the
                     # least to get one: an exact LP per run; Farkas certificate if none exists;
                     # feasibility at the window start only, not for all x)
    feasibility_margin: 1.0  # feasible policy: margin [input units per normalised QP row] at t0

qp:
  solver: MOREAU     # MOREAU (fast) | DIFFCP (reference)
  u_min: null
  u_max: null
  slack_weight: 1.0e6
  polish: true

metrics:
  tol: 1.0e-3        # ptsf_rate counts h >= -tol; ptsf_rate_strict / _certified use h >= 0
  fine_substeps: 10  # re-check every filter's rates between samples on a 10x finer grid of the
                     # held inputs (metrics.json <ctrl>.between_samples); 0 or 1: off

health:             # checks of the trained GP before any rollout (ptsf_torch/learning/health.py): uniform bound
                     # coverage >= 1 - m delta, a marginal-likelihood fit that did not diverge or hit a
                     # constraint bound, a finite posterior
  on_failure: raise  # raise: stop with the failed checks | warn: run anyway, failed checks marked in
                     # metrics.json (health) and the console table

output:
  save_arrays: true
  array_dtype: float32   # float32 | float64: floating arrays of rollouts.npz (metrics are float64 either way)
  figures: true
  formats: [png, pdf]
  plot_runs: 100
  animation: false  # run 0's arm and min h(t) as GIF/MP4 (robots; needs Pillow or ffmpeg)

hydra:
  job:
    chdir: false
  callbacks:         # one run per folder: a second run into a busy folder fails at once (ptsf_torch/app/jobs.py)
    run_folder_lock:
      _target_: ptsf_torch.app.jobs.RunFolderLockCallback
    sweep_errors:    # a sweep job's library error printed once, by its log line (jobs.py)
      _target_: ptsf_torch.app.jobs.SweepErrorCallback

# `python -m ptsf_torch.feasibility`: where the tightened QP of each filter is infeasible, on a
# 2-D grid of states at chosen times (ptsf_torch/feasibility.py; not used by ptsf_torch.app.train)
feasibility:
  times: null          # evaluation times [s]; null: every window start of safety.windows
  run: 0               # which Monte Carlo run's d (and GP) to use
  slice: q             # q: grid over (q_1, q_2) at velocity `fixed`; dq: grid over (dq_1, dq_2) at position `fixed`
  fixed: null          # the other block's value (m numbers); null: zeros for dq, q_d(t) (the reference) for q
  box: null            # [[lo, hi], [lo, hi]] of the grid; null: [-pi/2, pi] for q, [-10, 10] for dq
  resolution: 101      # grid points per axis
