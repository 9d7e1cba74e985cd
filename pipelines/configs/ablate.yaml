# pipelines/ablate.py: action_space | scaling | reproduce. The pipeline's stages (prep and pretrain shared
# and cached, finetune and evaluate per arm and training seed) and the ablation's arms.
runs_root: runs
# The IL baseline the RL gain is measured over, as strong as this machine allows: 64 routes (5,632
# samples) and 8 epochs. With 64 routes, validation L2 at 3 s plateaued from epoch 3 at 2.1 +- 0.25 m
# (epochs 1-12: results/rl_diagnosis.md); the local default pipeline's 16 routes give less data.
prep:
  num_routes: 64
  max_steps_per_route: 300
pretrain:
  epochs: 8
  model:
    preset: tiny
finetune:
  total_samples: 20480   # the action_space arms: the same runs as reproduce's top ladder point
  # Off here: a validation drive of 6 routes takes 50-300 s on 2 CPUs, and the 12 finetunes of reproduce
  # would spend about 50 drives (over an hour) on learning curves. The verdict is the held-out suites'.
  validation:
    every_samples: 0
tracking:
  tracking_uri: sqlite:///mlflow.db
  experiment: clear
# Each arm is evaluated on both held-out suites (its finetuned policy only); IL and the expert once, as
# reference rows. Local size: 5 routes per suite spread over it, 1 evaluation seed (3 training seeds per
# arm give each arm 15 episodes per suite). Measured: a VLA policy's 10 longest6 routes took about 10 min
# here (1.3-2.1 km, up to 1,130 steps each when it times out), so 10 routes per suite made the 12 arms'
# evaluations alone about 2.5 h of a reproduction meant to take about 2 h.
evaluate:
  seeds: 1
  route_limit: 5
ablation:
  seeds: 3          # training seeds per arm
  # Multiplies every arm's samples (the ladder keeps its 1 : 4 : 10). results/reproduction.md is scale 2.0
  # (2 h 07 min here): findings 1 (but for the longest6 CI over 5 routes) and 3 hold, 2 ties; at 1.0 (72-83
  # min) findings 1 and 2 do not hold (results/rl_diagnosis.md has both runs per seed).
  scale: 1.0
  action_spaces: [waypoint, control]   # at finetune.total_samples each
  # The paper's 10M / 40M / 100M points at local size, 1 : 4 : 10. Updates 8 / 16 / 40 at 8 epochs:
  # 256 / 512 / 1280 minibatch steps. The top point is runs E3 / E4 of results/rl_diagnosis.md.
  ladder:
    - {name: 10M, total_samples: 2048, total_batch: 256, minibatch: 64}
    - {name: 40M, total_samples: 8192, total_batch: 512, minibatch: 128}
    - {name: 100M, total_samples: 20480, total_batch: 512, minibatch: 128}
# reproduce: the ladder above in the waypoint action space plus control at its top point (100M) budget and
# batch, seeds x each; IL and the expert as reference rows; the three findings' verdicts written here.
reproduction:
  out_dir: results  # reproduction.md and reproduction.json (also in the parent run's folder)
