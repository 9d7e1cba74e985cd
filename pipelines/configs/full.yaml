# The local default pipeline: a small expert dataset, the tiny VLA pretrained on one CPU learner, then
# closed-loop PPO of the residual waypoint policy (1 learner, 1 simulator actor with 4 envs).
# Each stage's outputs go to runs/<stage>/<identity>/; the pipeline wires pretrain.data_dir and
# finetune.pretrain_checkpoint from the earlier stages' outputs.
runs_root: runs
prep:
  num_routes: 16
  max_steps_per_route: 300
pretrain:
  epochs: 8
  model:
    preset: tiny
finetune:
  total_samples: 8192
tracking:
  tracking_uri: sqlite:///mlflow.db
  experiment: clear
# IL (the pretrained VLA's own plan) vs CLEAR (the finetuned residual policy) vs the expert on both
# held-out suites, leaderboard protocol, deterministic policies. The pipeline wires the policies, the
# open-loop dataset and the finetune run (learning curve). Local size: 10 routes of each suite, spread
# over it (bench2drive: 2 per ability), 2 evaluation seeds; the full suites: evaluate.route_limit=null.
evaluate:
  seeds: 2
  route_limit: 10
  video:
    routes:
      - {suite: bench2drive, route_id: 10}
