# Stage pretrain at the paper's scale (CLEAR / SimLingo): InternVL3-1B with LoRA on 8 GPU learners,
# AdamW lr 3e-5, weight decay 0.1, cosine schedule, 14 epochs, per-GPU batch 12 (global 96).
# Needs the InternVL3-1B weights on local disk (model.pretrained_path) and learner-tagged GPU nodes.
data_dir: runs/prep/latest
runs_root: runs              # runs/pretrain/<identity>/: its own identity, apart from the local runs
epochs: 14
batch_size: 12
num_workers: 8
use_gpu: true
cpus_per_worker: 8
language_weight: 1.0
model:
  preset: internvl3-1b
  dtype: bfloat16
  lora_r: 32
  lora_alpha: 64
  lora_dropout: 0.1
  lora_targets: all-linear
  # The paper's camera input: one front image as 2 tiles of 448 x 448 (InternViT-300M-448px, 256 tokens
  # each after pixel shuffle), so 448 x 896, rendered at that size by prep / finetune (their env).
  image_height: 448
  image_width: 896
  num_tiles: 2
optim:
  lr: 3.0e-5
  weight_decay: 0.1
  warmup_steps: 500
cluster:
  address: auto
  learner_resource: learner   # the H100 node advertises learner: 8, one per GPU (infra/)
