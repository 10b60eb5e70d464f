# The SCAPE-trained features for the cross-dataset figures (S→F: trained on SCAPE, tested on FAUST_r), the same
# budget and settings as the shipped FAUST_r weights (450 steps, no augmentation). Research-only data, never shipped:
#   python tools/human_training_folder.py --sets scape --out runs/scape_shapes
#   OMP_NUM_THREADS=2 ds-registration train --config configs/train_scape.yaml -o runs/scape   (resumes automatically)
train:
  steps: 450               # as the shipped faust_r.pt
  pairs_per_step: 8
  samples: 1000
  learning_rate: 0.0002
  checkpoint_every: 10
  seed: 0
  init: lowpass
  align_poses: false       # SCAPE comes aligned: the run as it was (learning/poses.py)
  validate_every: 0
  snapshot_every: 150
data:
  folder: runs/scape_shapes   # relative to the repository; made by tools/human_training_folder.py --sets scape
  licence: >-
    Research-only: SCAPE (Stanford, research use), training split mesh000-050. The data is not shipped with or
    needed by this package.
method: {}
