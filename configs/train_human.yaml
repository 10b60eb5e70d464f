# Retraining the human features for robustness (issue 10): FAUST_r train + SCAPE train (research-only, never shipped),
# random rotations and anisotropic re-sampling as augmentation, no labels. Resumable:
#   python tools/human_training_folder.py          # links the shapes into runs/human_shapes (git-ignored)
#   OMP_NUM_THREADS=2 ds-registration train --config configs/train_human.yaml -o runs/human
# The latest checkpoint is kept in checkpoints/human/ (see checkpoints/README.md: copy it to runs/human to continue;
# derived from research-only data like the shipped weights; not in the package). Session 6: steps 500-2120; session 7: 2120-3000 (complete).
train:
  steps: 3000              # optimiser steps (the shipped faust_r.pt: 450)
  pairs_per_step: 8        # gradients summed over this many pairs (reference: 53)
  samples: 1000            # vertices drawn per shape per pair (reference: 2000)
  learning_rate: 0.0002    # Adam (as the shipped FAUST_r weights)
  checkpoint_every: 10     # steps between atomic checkpoints
  seed: 0
  init: lowpass            # start as the untrained matcher (principal directions of low-passed SHOT)
  augment_rotation_deg: 180.0  # each shape of a pair turned by its own uniformly random rotation
  augment_anisotropic: 0.0     # anisotropic copies: 0.3 is the plan, off for the first run (their preparation doubles its start-up)
  align_poses: false          # shapes come aligned (or turned at random above): the run as it was
  validate_every: 0
  snapshot_every: 100      # snapshots/weights_step_N.pt for `evaluate --weights runs/human`
data:
  folder: runs/human_shapes   # relative to the repository; made by tools/human_training_folder.py
  licence: >-
    Research-only: FAUST (MPI, non-commercial research licence; the FAUST_r remesh of the BCICP release) and SCAPE
    (Stanford, research use). The data is not shipped with or needed by this package.
method: {}
