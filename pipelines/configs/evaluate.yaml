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
heldout_log: results/heldout_log.jsonl  # one line per held-out drive (committed; absolute in a Ray job)
simulators:
  num_actors: 2         # both cores step envs; the VLA's forwards run here on one thread (acting_threads)
  envs_per_actor: 8     # a lane (one group of each actor) is 8 envs: one VLA forward of 8 samples
  groups_per_actor: 2   # two lanes: one steps while the VLA acts for the other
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
