# Stage finetune, local default (laptop, 2 CPUs): one CPU learner, two simulator actors with 8 envs each
# in 2 alternating lanes, residual waypoint policy on the tiny VLA from the pretrain stage.
# Scaling-ladder points: scaling_point=10M|40M|100M. Action-space ablation: policy.action_space=control.
pretrain_checkpoint: runs/pretrain/latest/vla.pt   # the last VLA pretrain made or reused
runs_root: runs              # finetuned.pt goes to runs/finetune/<identity>/ (runs/finetune/latest)
total_samples: 8192
num_learners: 1
rollout_groups: 2
collection:
  # sync lanes locally: every env takes exactly T steps per update, so a seed gives the same run (in
  # completion mode, which env takes how many steps depends on timing); the local simulators are CPU-bound,
  # not stalling, and rl_throughput measured completion no faster here (178 vs 184 samples/s).
  mode: sync
checkpoint_every: 4
ppo:
  total_batch: 512      # T = 512 / 16 envs = 32 steps per env per update
  minibatch: 128
  epochs: 3
  clip: 0.1
  gamma: 0.99
  gae_lambda: 0.95
  lr: 1.0e-3            # measured locally over 41k samples: DS 22 -> 39 (lr 3e-4: 22 -> 28)
policy:
  action_space: waypoint
simulators:
  # 2 simulator processes x 8 envs: one process tops out near 145 raw env steps/s here, and 16 envs
  # give the VLA batches of 8 (cheaper per sample than 2-4). benchmarks/rl_throughput.py
  # --actors 2 --overrides simulators.envs_per_actor=8: 184 samples/s (sync), against 144 with 2 x 4
  # envs and 114 with the former 1 x 4 (results/benchmarks/rl_throughput.json).
  num_actors: 2
  envs_per_actor: 8
  groups_per_actor: 2
  num_cpus_per_actor: 0.5   # the embedded node has 2 CPUs: 1 for the learner, 1 shared by the simulators
env:
  suite: train
