# Periodic flat-foot walking of Talos' legs (12 joints): patient morphology and 12 gait features in the task.
# Formulation, constraints and measured numbers: docs/walking.md.
problem:
  name: talos_walk
  variant: energy        # 16 task parameters, energy cost (configs/talos_walk_smooth.yaml: the earlier 8-parameter one)
  knots: 20              # collocation intervals (21 knot points), 'linear_acceleration' scheme
  L_T: 200               # samples per trajectory (what the network outputs)
  task_space:            # [low, high]: the DECLARED ranges in full (problem.py), uniform sampling. All are NLP
                         # parameters (the NLP is built once). Tasks where the step cannot be done are kept
                         # with outcome 'infeasible' (multistart below), never sampled around (docs/walking.md).
    height: [1.50, 1.95]         # m, patient: HAT and foot geometry (Winter's tables)
    weight: [45.0, 100.0]        # kg, patient: HAT 0.678 W, each leg 0.161 W (thigh, shank, foot)
    thigh_length: [0.32, 0.44]   # m, hip-knee (exoskeleton and patient)
    shank_length: [0.27, 0.38]   # m, knee-ankle
    step_length: [0.04, 0.24]    # m, swing sole from x = -step_length to +step_length
    step_width: [0.16, 0.26]     # m, lateral distance between the sole centres
    duration: [0.45, 1.4]        # s, step duration
    clearance: [0.01, 0.10]      # m, swing sole above the terrain line at the apex
    step_height: [-0.05, 0.12]   # m, stairs: landing sole at +h, trailing one at -h
    apex_timing: [0.3, 0.7]      # fraction of the step at the clearance apex
    ground_slope: [-0.15, 0.15]  # rad, uphill > 0
    pelvis_height: [0.85, 0.985] # mean pelvis height / straight-leg pelvis height
    trunk_pitch: [-0.1, 0.2]     # rad, mean forward lean of the pelvis (upper body)
    pelvis_sway: [0.0, 0.5]      # mean lateral pelvis shift towards the swing foot / step_width
    pelvic_rotation: [-0.1, 0.2] # rad, pelvis yaw at touchdown
    touchdown_speed: [0.0, 0.3]  # m/s, the LARGEST sole speed along the ground normal at touchdown (a bound)
  # Everything below repeats the 'energy' preset (problem.py VARIANTS) so that the config says it.
  effort_coefficient: 0.01       # W/(N m)^2 = 1/K^2 at a 160 N m joint: Joule losses = 0.01 * integral sum_j (w_j u_j)^2 dt
  motor_constants: effort_limit  # K_j proportional to the URDF effort limit (w_j = 160 / tau_max_j; robots/talos.py)
  touchdown: bound               # landing normal speed <= touchdown_speed: the impact loss decides the landing
  multistart: {k: 3, elastic: true, start_iter: 150}  # original solves: best of 3 starts (half-sitting, IK,
                                 # nearest solved neighbour), each stopped at 150 iterations (the optima need <= ~126);
                                 # where none converges, the elastic verdict (problems/elastic.py): the least constraint
                                 # violation reachable, > elastic_tol (1e-4) 'infeasible' with scalar_ms_violation, else one
                                 # more start from the elastic point, then a continuation from the nearest solved task
                                 # (multistart.DEFAULTS: 6 solves). The elastic verdict is what lets the starts stop early:
                                 # Ipopt's own Infeasible_Problem_Detected came at 284-474 iterations. Measured: README.
  impact_weight: 1.0             # impact loss 1/2 dv^T M dv [J]
  friction_mu: 0.6               # inscribed pyramid |f_x|, |f_y| <= mu f_z / sqrt 2 (wrench and impulse)
  yaw_torque_mu: 0.02            # m, |t_z| <= 0.02 f_z (and for the impulse)
  min_normal_force: 50.0         # N
  cop_margin: 0.02               # m, CoP (and impulse CoP) this far inside the sole
  knee_min: 0.2                  # rad, stance knee lower bound
  max_pelvis_tilt: 0.3           # rad, from the vertical (gravity)
  max_pelvis_yaw: 0.3            # rad
  # max_pelvis_roll: 0.15        # rad, sideways lean bound (off: the tilt bound alone; at 0.15 the same closed-loop walks fell, docs/simulation.md)
  foot_separation: 0.14          # m, swing sole centre at y <= -0.14 (knots and interior points)
  max_landing_speed: 1.0         # m/s per axis (a safety bound: the impact loss keeps the landing soft)
  max_landing_angular_speed: 3.0 # rad/s per axis
  limit_margin: 0.97             # fraction of the URDF velocity / torque limits used in the NLP
  apex_warp: rational            # clearance profile O(s^2) at lift-off for every apex_timing ('power', the earlier
                                 # one, rose as s^1.15 at apex 0.3: 31 of the 1000 tasks' 46 rejections, docs/walking.md)
  interior_points: [0.25, 0.5, 0.75]  # swing foot, pelvis and joint-range rows at the quarter points too (1.19x CPU)
  interior_wrench: true          # stance wrench (normal force, friction, CoP, yaw torque) also at the interval midpoints,
  interior_torque: true          # and the joint torque limits: the validator's between-knot failures of fast steps (docs/walking.md)
  position_limit_margin: 0.005   # rad, URDF joint range shrunk at both ends (the samples between knots stay inside)
  posture_weight: 1.0e-3         # regularisers (<= 5 % of J at the median task, docs/walking.md)
  jerk_weight: 2.0e-6
  accel_weight: 0.0
  cost_scale: 100.0              # J0 [J], nominal cost (median J)
  T_scale: 0.1
  solver:                        # problems/backends.py; the levers: benchmarks/bench_walk.py --levers
    backend: ipopt               # sqpmethod + osqp crashed; fatrop (on the stage form) 0.44-0.88x and less robust (README)
    codegen: auto                # per-block C (-O1), compiled once and cached: 2.1x the SX interpreter
    warm_mu_init: 1.0e-3         # guided solves from a trajectory: 20 instead of 30 iterations (20/20 validated)
    # guided_max_iter: the problem's default, 150 (talos_walk/problem.py): guided attempts converge in <= 111
    # iterations; the failures' 500 + 500 took 89% of a guided stage's CPU (README, "The solver layer")
    options:
      mumps_pivot_order: 0       # AMD: 1.17x METIS (5) on compiled solves, same X (README); both >> the default (7)
      mumps_scaling: 0           # MUMPS without its scaling: 1.13x (40 tasks) / 1.08x (21, with the midpoint rows), the
      mumps_permuting_scaling: 0 # same iterations on every task, optima to 3e-10 (README, benchmarks/ab_solver.py)
      tol: 1.0e-6                # 1e-4 moves the returned optimum by 0.035 rad (median): above the 0.01 rad target
      acceptable_tol: 1.0e-4
      max_iter: 500
      expect_infeasible_problem: "yes"  # restoration as soon as the violation stalls: the short / low-sway corner, where
                                 # 3 starts ran to the limit, ends Infeasible_Problem_Detected in 230-330 iterations;
                                 # feasible tasks reach the same optima (docs/walking.md)
gtl:
  method: gtl0
  n_tasks: 200           # multistart k = 3: ~4 CPU s per task median, p90 25 s (docs/walking.md, 156 tasks): ~15-30 min on 2 cores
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
  # A budget in gradient steps with a cosine schedule; the returned weights are those of the evaluation
  # with the best validation mean of the metric (norm-inf on the 12 joint positions, rad). The schedule
  # is the one chosen on the swing-up's validation split (configs/swingup.yaml); the walking training
  # curves (gtl report) show where it converges. The old 300-epoch early-stopped fit was still
  # improving at epoch 298.
  steps: 6000
  batch_size: 32
  lr: 0.001
  warmup_steps: 300
  lr_schedule: cosine
  min_lr: 1.0e-5
  eval_every: 250
  patience: 0
  loss: problem           # the guided penalty's norm (problem.channel_scales / T_scale)
  select: metric
  select_statistic: mean
  seed: 0
  num_threads: 2          # training runs between solve stages, when both cores are free (2300 vs 1160 trajectories/s)
execution:
  executor: process
  workers: 0
evaluation:
  n_tasks: 50
  seed: 10000
  thresholds: [0.01, 0.05]
