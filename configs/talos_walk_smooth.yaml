# The earlier walking problem (8 task parameters: step length / width, clearance, T_min, T_max,
# thigh / shank scale, payload; torque^2 + posture regulariser; trapezoidal scheme), kept as the
# 'smooth' variant of the same problem class (problem.py VARIANTS; docs/walking.md).
problem:
  name: talos_walk
  variant: smooth        # every other option takes the variant's preset (VARIANTS['smooth'])
  knots: 20
  L_T: 200
  task_space:
    step_length: [0.06, 0.16]
    step_width: [0.17, 0.22]
    clearance: [0.03, 0.07]
    T_min: [0.6, 0.7]
    T_max: [0.9, 1.1]
    thigh_scale: [0.9, 1.1]
    shank_scale: [0.9, 1.1]
    payload_mass: [0.0, 10.0]
  solver:                        # problems/backends.py
    backend: ipopt
    codegen: auto                # per-block C, compiled once and cached (~/.cache/gtl-pipeline/codegen)
    options:
      mumps_pivot_order: 0
      tol: 1.0e-6
      acceptable_tol: 1.0e-4
      max_iter: 500
gtl:
  method: gtl0
  n_tasks: 200           # ~1 CPU s per cold solve (docs/walking.md): 200 tasks take ~2 min on 2 cores
  shard_size: 25
  rho: 1.0
  gamma: 1.0
  seed: 0
network:
  n_hidden_layers: 1
  hidden_size: 200
  n_up: 5
  kernel_size: 5
training:
  epochs: 300
  batch_size: 32
  lr: 0.001
  patience: 40
  seed: 0
  num_threads: 0
execution:
  executor: process
  workers: 0
evaluation:
  n_tasks: 50
  seed: 10000
  thresholds: [0.01, 0.05]
