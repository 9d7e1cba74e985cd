# pipelines/full.py at the paper's scale, as infra/kuberay/rayjob.yaml and infra/README.md submit it:
# the pretrain and finetune sections are pipelines/configs/pretrain_paper.yaml and finetune_paper.yaml
# (tests/test_infra.py checks they stay equal), with the cluster and tracking sections the pipeline's
# stages share. The cluster-specific paths are passed on the command line, not written here:
#   runs_root=/mnt/clear/runs  tracking.tracking_uri=http://<MLflow every node reaches>:5000
#   pretrain.model.pretrained_path=/mnt/clear/models/InternVL3-1B
# evaluate has no paper-scale config yet: it runs with its defaults, in finetune's env (the paper camera).
# prep's shard tasks ask for the sim tag (8 per simulator node: 32 at once), not the shared
# cluster.simulator_resource (accelerator_type:V100, which Ray advertises once per node: 4 at once).
runs_root: runs
prep:
  task_resource: sim
  num_routes: 17600
  max_steps_per_route: 300
  sample_every: 1
  routes_per_task: 8
  env:
    suite: train
    image_width: 896
    image_height: 448
    pixels_per_metre: 14.0
pretrain:
  epochs: 14
  batch_size: 12
  num_workers: 8
  use_gpu: true
  cpus_per_worker: 8
  language_weight: 1.0
  model:
    preset: internvl3-1b
    dtype: bfloat16
    lora_r: 32
    lora_alpha: 64
    lora_dropout: 0.1
    lora_targets: all-linear
    image_height: 448
    image_width: 896
    num_tiles: 2
  optim:
    lr: 3.0e-5
    weight_decay: 0.1
    warmup_steps: 500
finetune:
  total_samples: 100000000
  num_learners: 8
  use_gpu: true
  cpus_per_learner: 4
  max_failures: 3
  checkpoint_every: 20
  keep_checkpoints: 2
  mlflow_checkpoint_every: 25
  rollout_groups: 2
  ppo:
    total_batch: 16384
    minibatch: 4096
    epochs: 3
    clip: 0.1
    gamma: 0.99
    gae_lambda: 0.95
    lr: 2.5e-4
    lr_schedule: linear
    ent_coef: 0.01          # CaRL's, as finetune_paper.yaml (the local defaults differ)
  policy:
    action_space: waypoint
    init_concentration: 5.0
  env:
    image_width: 896
    image_height: 448
    pixels_per_metre: 14.0
  collection:
    mode: completion
  simulators:
    num_actors: 32
    envs_per_actor: 2
    groups_per_actor: 2
    parallel_envs: true
    simulator_resource_per_actor: 0.001
    num_gpus_per_actor: 1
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
  learner_resource: learner
tracking:
  tracking_uri: http://127.0.0.1:5000
  experiment: clear
