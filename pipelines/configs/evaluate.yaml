# Stage evaluate, local default: the pretrain checkpoint (IL row), the finetuned policy (CLEAR row) and the
# privileged expert on both held-out suites, 3 evaluation seeds per route, leaderboard protocol.
# Quick look: route_limit=3 seeds=1. No Ray: simulators.backend=local. Drop a row: policies.expert=null.
# Learning curve: finetune_run_id=<the finetune stage's MLflow run id>.
policies:
  IL: runs/pretrain/latest/vla.pt
  CLEAR: runs/finetune/latest/finetuned.pt
  expert: expert
baseline: IL
suites: [longest6, bench2drive]
seeds: 3
route_limit: null
runs_root: runs
simulators:
  num_actors: 1
  envs_per_actor: 4     # the VLA runs once per step batched over these envs
  groups_per_actor: 2   # two lanes: one group steps while the VLA acts for the other
  autoreset: false      # the episode runner resets each env for its next job
open_loop:
  enabled: true
  data_dir: runs/prep/latest
  split: val
  horizons: [1.0, 2.0, 3.0]
video:
  routes:
    - {suite: longest6, route_id: 0}
  policies: [IL, CLEAR]
