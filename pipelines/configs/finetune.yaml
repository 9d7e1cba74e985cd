# Stage finetune, local default (laptop, 2 CPUs): one CPU learner, one simulator actor with 8 envs in 2
# alternating lanes, residual waypoint policy on the tiny VLA from the pretrain stage.
# Scaling-ladder points: scaling_point=10M|40M|100M. Action-space ablation: policy.action_space=control.
pretrain_checkpoint: runs/pretrain/latest/vla.pt   # the last VLA pretrain made or reused
runs_root: runs              # finetuned.pt goes to runs/finetune/<identity>/ (runs/finetune/latest)
total_samples: 8192
num_learners: 1
rollout_groups: 2
collection:
  # sync lanes locally: every env takes exactly T steps per update, so a seed gives the same run (in
  # completion mode, which env takes how many steps depends on timing); the local simulators are CPU-bound,
  # not stalling: rl_throughput measured completion within noise of sync here (238 vs 225 samples/s).
  mode: sync
checkpoint_every: 4
keep_checkpoints: 2          # Ray Train checkpoints left on storage (the latest resumes a run)
mlflow_checkpoint_every: 1   # every checkpoint's policy to MLflow too (tiny here)
# gamma, epochs, ent_coef and init_concentration: chosen by the diagnosis on validation routes
# (results/rl_diagnosis.md). Less exploration noise cut off-road training ends (~80 % -> ~63 %);
# gamma 0.999 removed the incentive to slow down before a crash. A validation DS gain is NOT shown: the
# same settings gave val DS 46.0 and 20.8 after 20,480 samples in two runs from different initial policies.
ppo:
  total_batch: 512      # T = 512 / 8 envs = 64 steps per env per update
  minibatch: 128
  epochs: 8             # more minibatch steps per sample at local budgets (approx_kl stayed 0.003-0.005)
  clip: 0.1
  gamma: 0.999          # at 0.99, 5 Hz, putting off a crash one step pays more than a step's progress on long routes
  gae_lambda: 0.95
  lr: 1.0e-3
  # Constant: on the validation stream's long routes (validation.family=longest6, 6 routes, 20,480 samples,
  # results/rl_diagnosis.md "Long-route validation") val DS 18.3 at seeds 0-2 against 11.6 annealed linearly
  # (linear - constant -6.7, 95 % CI [-19.3, 5.3]), IL 2.7; but seeds 3-5 at constant gave 8.3, so over 6
  # seeds constant is 13.3 and the two schedules are within seed noise. Kept as the paper-neutral choice; the
  # mixed mini-suite (routes 0-9, 8 short) had preferred linear and did not predict longest6.
  lr_schedule: constant
  ent_coef: 0.0         # 0.01 held alpha + beta near 10: 0.6 m lateral noise, 80 % of training episodes off-road
policy:
  action_space: waypoint
  init_concentration: 30.0   # alpha = beta = 30: 0.26 m lateral, 0.64 m/s speed exploration noise (std)
simulators:
  # 1 simulator process x 8 envs in 2 lanes: the learner and the simulator process each get one of the 2
  # cores, and the VLA runs at batch 4. benchmarks/rl_throughput.py (results/benchmarks/rl_throughput.json):
  # 225 samples/s, against 187 with 2 processes x 8 envs (3 busy processes on 2 cores) and 114 with the
  # former 1 x 4.
  num_actors: 1
  envs_per_actor: 8
  groups_per_actor: 2
env:
  suite: train
# Evaluation during finetuning: every 4096 samples (and at 0 and at the end) a deterministic drive of
# validation routes 0-5 (a seed stream disjoint from training and from the held-out suites), logged as
# val/* at the sample counter: the run's learning curve, and the evaluate stage's learning-curve plot.
validation:
  every_samples: 4096
  routes: 6
