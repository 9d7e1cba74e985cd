# Stage pretrain, local default: the tiny VLA preset on the local prep dataset, one CPU learner.
# Paper scale: model.preset=internvl3-1b, num_workers=8, use_gpu=true, optim.lr=3e-5, epochs=14,
# batch_size=12 (see pretrain_paper.yaml).
data_dir: runs/data
output_dir: runs/pretrain
run_name: pretrain
epochs: 8
batch_size: 16
model:
  preset: tiny
