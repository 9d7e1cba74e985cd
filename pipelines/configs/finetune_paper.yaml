# Stage finetune at paper scale ("Heterogeneous Finetuning Pipeline"): 64 simulators, two per V100
# (32 actors, one V100 and both its servers each), 8 H100 learners (8 simulators each, in 2 alternating groups of 4),
# DD-PPO with total / mini batch 16384 / 4096 over 100M samples.
# Submit: ray job submit --working-dir . -- python pipelines/finetune.py --config pipelines/configs/finetune_paper.yaml
# Scaling ladder: add scaling_point=10M (1024 / 256) or scaling_point=40M (4096 / 1024).
pretrain_checkpoint: runs/pretrain/latest/vla.pt
runs_root: runs              # runs/finetune/<identity>/: its own identity, apart from the local runs
total_samples: 100000000
num_learners: 8
use_gpu: true
cpus_per_learner: 4
max_failures: 3
checkpoint_every: 20
# Retention: 100M / 16384 = 6,104 updates, 305 checkpoints, each embedding the 1B VLA. Two stay on storage
# (resume), and every 25th (every 500 updates, ~8.2M samples) also goes to MLflow: 12, plus the final.
keep_checkpoints: 2
mlflow_checkpoint_every: 25
rollout_groups: 2     # collection.mode=sync only
ppo:
  total_batch: 16384    # T = 16384 / 64 simulators = 256 steps per simulator per update
  minibatch: 4096
  epochs: 3
  clip: 0.1
  gamma: 0.99
  gae_lambda: 0.95
  lr: 2.5e-4
  lr_schedule: linear
  # CaRL's entropy bonus and concentration, written out: the local defaults (gamma 0.999, 8 epochs, no
  # entropy bonus, concentration 30) were tuned at 20k samples on one seed (results/rl_diagnosis.md), and
  # whether they carry to 16384-sample batches over 100M samples is unmeasured.
  ent_coef: 0.01
policy:
  action_space: waypoint
  init_concentration: 5.0
# The paper's camera (pretrain_paper.yaml's model: 2 tiles of 448 x 448), over the local default's view:
# 896 x 448 px at 14 px/m is the same 64 m x 32 m as 128 x 64 at 2 px/m, so only the resolution changes.
env:
  image_width: 896
  image_height: 448
  pixels_per_metre: 14.0
collection:
  mode: completion      # act on whichever simulators are ready: a 2 s CARLA stall holds only its own envs
simulators:
  # 64 simulators as the paper runs them: two CARLA servers per V100, one actor per V100 hosting both, each
  # server its own group, stepped concurrently (parallel_envs): neither waits for the other's step.
  num_actors: 32
  envs_per_actor: 2
  groups_per_actor: 2
  parallel_envs: true
  simulator_resource_per_actor: 0.001   # the V100 tag only pins the node
  num_gpus_per_actor: 1                 # one V100 per actor: its two servers render on it
  num_cpus_per_actor: 2
  step_timeout_s: 120
  restart_timeout_s: 600
preemption:
  enabled: true
  threshold: 0.6
  min_fraction: 0.25
cluster:
  address: auto
  simulator_resource: "accelerator_type:V100"
  # The H100 node advertises learner: 8 (infra/). Not accelerator_type:H100: Ray gives that tag once per
  # node (value 1), and each learner asks for 1 of its tag, so 8 learners on one 8-GPU node never start.
  learner_resource: learner
tracking:
  tracking_uri: http://127.0.0.1:5000   # an MLflow server every node reaches (see README)
  experiment: clear
