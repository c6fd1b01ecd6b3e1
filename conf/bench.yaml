# `python -m ptsf_torch.bench`: performance of the control step, batching, the full experiment
# and GP training, against a straightforward one-run-at-a-time baseline. Results: bench.json,
# bench.md and a printed table in the Hydra run directory.
defaults:
  - config
  - _self_

progress: false
bench:
  quick: false             # seconds-long smoke mode (tiny sizes); numbers are then meaningless
  threads: 1               # torch intra-op threads for items 1, 2 and 5 (small tensors: 1 is fastest)
  latency_steps: 1500      # item 1: control steps of one robot, timed one by one
  batch_sizes: [1, 10, 100, 1000]
  throughput_steps: 200    # item 2: steps per batch size
  exported_step: true      # item 3: the TorchScript artefact's single-robot step
  numba_step:              # the deployed numba step (control/numba_step.py) and its floor (app/bench_numba.py)
    enabled: true
    calls: 3000            # closed-loop calls at R = 1 (the default experiment's 3 s)
    big_runs: 1000         # R of the throughput row
    big_steps: 100
    parity: true           # whole-step parity with the TorchScript artefact, all runs (PTSGPC, PTSC)
  full_experiment: true    # item 3: the two-link experiment in a child process
  experiment_overrides: ["+experiment=two_link", "progress=false"]
  gp_sizes: [900, 2500, 10000]
  gp_fit_iterations: 5     # item 4: marginal-likelihood steps timed (per-iteration time reported)
  baseline_steps: 200      # item 5: baseline control steps measured (then extrapolated)
  streaming:                # item 7: peak memory of batched studies (child processes; the full set
                            # takes ~20 min at horizon 0.5 s): off unless enabled
    enabled: false
    only: false             # run item 7 alone
    horizon: null           # sim.horizon of the child studies (null: the config's)
    save_arrays: true
    studies: [[250, null], [2000, 250], [10000, 250]]   # [runs, sim.batch_size or null]
  gp_scale:                 # GP at scale (app/bench_gp_scale.py: Kronecker vs dense fit, sgpr at
                            # 10k / 50k scattered 14-D points, posterior step cost): minutes, off
    enabled: false          # unless enabled (or alone: python -m ptsf_torch.app.bench_gp_scale)
  finetune:                 # item 8: the default fine-tuning run, in a child process
    enabled: true
    overrides: ["+experiment=two_link_finetune", "progress=false"]
    target_s: 120.0         # the target on the 2-core development machine
  targets:                  # the step, experiment, memory and start-up targets
    step_median_ms: 0.25
    step_p99_ms: 1.0
    experiment_s: 10.0
    experiment_speedup: 30.0
    throughput_r1000: 400000.0
    deployed_median_us: 50.0   # the deployed step at R = 1 (numba_step)
    deployed_p99_us: 200.0
    peak_memory_gib: 4.0
    import_s: 2.0           # start-up on this 2-core machine
    help_s: 3.0
  robot_dynamics:           # one batched M, C, G call per backend and robot (conf/robot)
    enabled: true
    robots: [iiwa7, panda, planar3, two_link_urdf]
    backends: [autograd, pinocchio]   # pinocchio also times pinocchio_loop (all terms in a Python loop)
    batch_sizes: [1, 100, 1000]
    repeats: 7
    target_speedup: 50.0    # pinocchio vs autograd at R = 100 on the iiwa7
