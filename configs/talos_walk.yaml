# Periodic flat-foot walking of Talos' legs (12 joints), morphology in the task: the flagship problem.
# Formulation, constraints and measured numbers: docs/walking.md.
problem:
  name: talos_walk
  knots: 20              # trapezoidal collocation intervals (21 knot points)
  L_T: 200               # samples per trajectory (what the network outputs)
  task_space:            # [low, high]; uniform sampling. All are NLP parameters (the NLP is built once).
    step_length: [0.06, 0.16]    # m, half stride: swing sole from x = -step_length to +step_length
    step_width: [0.17, 0.22]     # m, lateral distance between the sole centres
    clearance: [0.03, 0.07]      # m, swing sole height at mid-step (profile clearance * (4s(1-s))^2)
    T_min: [0.6, 0.7]            # s, duration lower bound
    T_max: [0.9, 1.1]            # s, duration upper bound
    thigh_scale: [0.9, 1.1]      # hip-knee length scale
    shank_scale: [0.9, 1.1]      # knee-ankle length scale
    payload_mass: [0.0, 10.0]    # kg, point mass on the pelvis (robots.talos.PAYLOAD_OFFSET)
  min_normal_force: 50.0         # N, stance normal force lower bound
  friction_mu: 0.6               # friction pyramid (stance wrench and impact impulse)
  cop_margin: 0.02               # m, CoP stays this far inside the sole
  knee_min: 0.2                  # rad, stance knee lower bound (no straight-knee singularity)
  max_pelvis_tilt: 0.3           # rad
  max_pelvis_yaw: 0.3            # rad
  foot_separation: 0.14          # m, swing sole centre at y <= -foot_separation
  max_landing_speed: 0.3         # m/s per axis, swing sole before impact
  max_landing_angular_speed: 1.0 # rad/s per axis
  limit_margin: 0.97             # fraction of the URDF velocity / torque limits used in the NLP
  posture_weight: 0.1            # regulariser towards half-sitting (removes a solution-map jump)
  torque_ref: 100.0              # N m, unit of the posture / acceleration regularisers
  accel_weight: 1.0e-4
  cost_scale: 1600.0             # J0, nominal cost
  T_scale: 0.1
  ipopt:
    mumps_pivot_order: 5         # METIS ordering: 2-4x faster per iteration than the default
    tol: 1.0e-6
    acceptable_tol: 1.0e-4
    max_iter: 500
gtl:
  method: gtl0
  n_tasks: 200           # ~1 CPU s per cold solve: 200 tasks take ~2 min on 2 cores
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
