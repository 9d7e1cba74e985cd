# The local default pipeline: a small expert dataset, the tiny VLA pretrained on one CPU learner, then
# closed-loop PPO of the residual waypoint policy (1 learner, 1 simulator actor with 4 envs).
prep:
  output_dir: runs/data
  num_routes: 16
  max_steps_per_route: 300
pretrain:
  output_dir: runs/pretrain
  run_name: pretrain
  epochs: 8
  model:
    preset: tiny
finetune:
  output_dir: runs/finetune
  run_name: finetune
  total_samples: 8192
tracking:
  tracking_uri: sqlite:///mlflow.db
  experiment: clear
