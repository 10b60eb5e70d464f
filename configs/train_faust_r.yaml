# Unsupervised training of the Deep Shells features on FAUST_r (research-only data, never shipped).
# ds-registration train --config configs/train_faust_r.yaml -o runs/faust_r   (resumes automatically)
train:
  steps: 2000              # optimiser steps
  pairs_per_step: 8        # gradients summed over this many pairs (reference: 53)
  samples: 2000            # vertices drawn per shape per pair (reference)
  learning_rate: 0.0001    # Adam (reference)
  checkpoint_every: 20     # steps between atomic checkpoints
  seed: 0
data:
  dataset: faust_r         # train split tr_reg_000-079
  root: ""                 # "" = $DS_REGISTRATION_DATA, else ../shared/data
method: {}                 # overrides of configs/default.yaml (e.g. matching: {schedule: [...]})
