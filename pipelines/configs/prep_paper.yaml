# Stage prep at the paper's scale: the expert's dataset for pretrain_paper.yaml. The paper pretrains on
# SimLingo's CARLA dataset, "about 3.1 million samples at 4 fps"; this is the same size drawn here.
# Size: at sample_every 1 (5 fps, the nearest to 4 at 5 Hz control) a route gives about 176 samples
# (the local 64-route set: 5,632 samples at sample_every 2, 88 per route), so 17,600 routes ~ 3.1M
# samples. An estimate from route lengths, not a measured paper-scale run.
# Storage: 896 x 448 x 3 bytes a frame (1.2 MB raw, zstd-compressed in the shards): put runs_root on the
# shared storage every node reaches (infra/README.md), not on a node's disk.
# Submit: ray job submit --working-dir . -- python pipelines/prep.py --config pipelines/configs/prep_paper.yaml
runs_root: runs
num_routes: 17600
max_steps_per_route: 300
sample_every: 1
routes_per_task: 8
env:
  suite: train
  # The paper's camera: 2 tiles of 448 x 448 (pretrain_paper.yaml's model), the local view's 64 m x 32 m.
  image_width: 896
  image_height: 448
  pixels_per_metre: 14.0
# Each prep task asks for 1 of this tag. The simulator nodes advertise sim: 8 (infra/), so 32 tasks run at
# once; accelerator_type:V100 is 1 per node, which would run only 4 (one per node).
task_resource: sim
cluster:
  address: auto
