# Stage pretrain, local default: the tiny VLA preset on the local prep dataset, one CPU learner.
# Paper scale: model.preset=internvl3-1b, num_workers=8, use_gpu=true, optim.lr=3e-5, epochs=14,
# batch_size=12 (see pretrain_paper.yaml).
data_dir: runs/prep/latest   # the last dataset prep made or reused
runs_root: runs              # vla.pt goes to runs/pretrain/<identity>/ (runs/pretrain/latest: the last one)
epochs: 8
batch_size: 16
model:
  preset: tiny
