# Stage finetune, local default (laptop, 2 CPUs): one CPU learner, one simulator actor with 4 envs in
# 2 alternating groups, residual waypoint policy on the tiny VLA from the pretrain stage.
# Scaling-ladder points: scaling_point=10M|40M|100M. Action-space ablation: policy.action_space=control.
pretrain_checkpoint: runs/pretrain/latest/vla.pt   # the last VLA pretrain made or reused
runs_root: runs              # finetuned.pt goes to runs/finetune/<identity>/ (runs/finetune/latest)
total_samples: 8192
num_learners: 1
rollout_groups: 2
checkpoint_every: 4
ppo:
  total_batch: 512      # T = 512 / 4 envs = 128 steps per env per update
  minibatch: 128
  epochs: 3
  clip: 0.1
  gamma: 0.99
  gae_lambda: 0.95
  lr: 1.0e-3            # measured locally over 41k samples: DS 22 -> 39 (lr 3e-4: 22 -> 28)
policy:
  action_space: waypoint
simulators:
  num_actors: 1
  envs_per_actor: 4
  groups_per_actor: 2
env:
  suite: train
