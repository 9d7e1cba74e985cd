# Stage prep, local default: a dataset small enough to drive in a couple of minutes on 2 cores.
runs_root: runs            # the dataset goes to runs/prep/<identity>/ (runs/prep/latest: the last one)
num_routes: 16
max_steps_per_route: 300
sample_every: 2
env:
  suite: train
  image_width: 128
  image_height: 64
