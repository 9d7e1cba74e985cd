"""Imitation learning of the VLA (the paper's pretraining): the training set checked and hashed, batches
and the schedule, and one DDP learner's loop. ``pipelines/pretrain.py`` runs the loop on the learner group."""
