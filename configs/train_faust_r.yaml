# Unsupervised training of the Deep Shells features on FAUST_r (research-only data, never shipped).
# ds-registration train --config configs/train_faust_r.yaml -o runs/faust_r   (resumes automatically)
train:
  steps: 1500              # optimiser steps
  pairs_per_step: 8        # gradients summed over this many pairs (reference: 53)
  samples: 1000            # vertices drawn per shape per pair (reference: 2000; 1000 is 3.6x cheaper on CPU)
  learning_rate: 0.0002    # Adam (reference: 1e-4 over ~2400 steps of 53 pairs; fewer, smaller steps here)
  checkpoint_every: 10     # steps between atomic checkpoints
  seed: 0
  init: lowpass            # start as the untrained matcher (principal directions of low-passed SHOT)
data:
  dataset: faust_r         # train split tr_reg_000-079
  root: ""                 # "" = $DS_REGISTRATION_DATA, else ../shared/data
method: {}                 # overrides of configs/default.yaml (e.g. matching: {schedule: [...]})
