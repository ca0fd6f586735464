# Cart-pole swing-up: the fast problem (tens of ms per solve). `make iteration` uses this by default.
problem:
  name: swingup
  intervals: 50          # Hermite-Simpson intervals
  L_T: 200               # samples per trajectory (what the network outputs)
  task_space:            # [low, high]; uniform sampling
    pole_mass: [0.2, 0.4]        # kg
    pole_length: [0.5, 0.6]      # m
    T_min: [1.4, 1.7]            # s (inactive: the optimum takes all the time it may, T = T_max)
    T_max: [1.8, 2.0]            # s
    initial_angle: [-0.5, 0.5]   # rad; the swing direction flips at 0
    # These ranges keep one pump-count regime (200/200 sampled optima swing once; with T_max up to 2.3 s
    # and pole_length down to 0.45 m, 17% pumped twice, a second switching surface the network
    # averaged over: median error 1.1 rad there). What is left is the switching surface at theta0 = 0.
  force_max: 20.0
  track_half_length: 1.5
gtl:
  method: gtl0
  n_tasks: 1000
  shard_size: 100
  rho: 1.0               # relative to the normalised cost J/J0 (see docs/architecture.md)
  gamma: 1.0
  seed: 0
  train_window: 1        # train W^k on iteration k only (the paper's GTL-0); 0 = on all iterations so far
network:
  n_hidden_layers: 1
  hidden_size: 200
  n_up: 5
  kernel_size: 5
training:
  # A budget in gradient steps with a cosine schedule; the returned weights are those of the evaluation
  # with the best validation median of the metric (norm-inf on pole_theta, rad); no early stopping.
  # Chosen on the validation split (100 of 1000 optima, benchmarks/learning_curve.py): median 0.023 rad
  # (train 0.023: no overfitting); lr 1e-3: 0.032; lr 1e-3 and the standardised loss instead of the
  # penalty's norm: 0.050; 60000 steps at lr 1e-3: 0.017 (more steps still help, at twice the cost);
  # the old settings (standardised loss, early stopping on the validation loss): 0.227, stopped at epoch 104.
  steps: 30000
  batch_size: 32
  lr: 0.003
  warmup_steps: 500
  lr_schedule: cosine
  min_lr: 1.0e-5
  eval_every: 500
  patience: 0             # 0: train the whole budget (the validation loss is dominated by a few tasks
                          # near the switching surface and rises while the metric still improves)
  loss: problem           # the guided penalty's norm: problem.channel_scales / T_scale (pole_theta: 1 rad)
  select: metric
  select_statistic: median
  seed: 0
  num_threads: 1      # this small net is no faster on 2 threads (5490 vs 5785 trajectories/s, idle machine),
                      # and much slower when the cores are shared; 0: every core
execution:
  executor: process
  workers: 0             # one per core
evaluation:
  n_tasks: 200
  seed: 10000
  thresholds: [0.01, 0.05, 0.1, 0.2]   # 0.01 rad is the paper's tolerance; the swing-up moves 3 rad in 0.5 s
