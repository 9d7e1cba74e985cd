# The local default pipeline: a small expert dataset, then the tiny VLA pretrained on one CPU learner.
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
tracking:
  tracking_uri: sqlite:///mlflow.db
  experiment: clear
