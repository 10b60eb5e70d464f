# Session 31: the animal set's feature file animals.pt continued from its step 1200 for 300 steps with the
# left-right term (train.chirality; docs/training.md "Session 31": measured and not kept - the matcher got worse).
# Research-only data, never committed. Reproduce (the twins are found first, 32 registrations, and kept in twins.npz):
#   mkdir -p runs && cp -r checkpoints/animals runs/animals_chiral     # its step 1200, trained without the term
#   OMP_NUM_THREADS=2 ds-registration train --config configs/train_smal_r_chiral.yaml -o runs/animals_chiral
train:
  steps: 1500              # optimiser steps (session 8: 1.1-1.7 s a step on the 2-core CPU; 250 steps in session 6 at 11-22 s)
  pairs_per_step: 8        # gradients summed over this many pairs (reference: 53)
  samples: 1000            # vertices drawn per shape per pair (reference: 2000; 1000 gives 3x the pairs in the same time)
  learning_rate: 0.0002    # Adam (as the shipped FAUST_r weights)
  checkpoint_every: 5      # steps between atomic checkpoints
  seed: 0
  init: lowpass            # start as the untrained matcher (principal directions of low-passed SHOT)
  augment_rotation_deg: 0.0  # none; the shapes' own poses (SMAL_r is not aligned: 17 of 40 random pairs face 127-179 deg apart)
  align_poses: false         # as given (the second feature file, animals_aligned.pt: configs/train_smal_r_aligned.yaml)
  augment_anisotropic: 0.0   # off for this run (its budget); see docs/training.md
  validate_every: 0        # Euclidean-proxy errors on the labelled pairs below at the last step (geodesic: evaluate --dataset folder)
  snapshot_every: 100       # snapshots/weights_step_N.pt
  chirality: 10.0          # the left-right term (matching/loss.chirality_loss), from step 1200 of the run this continues
  chirality_shapes: 2      # shapes a step against their mirror images (twins.npz: each found by the default call)
data:
  folder: ../shared/data/SMAL_r_train/off_gz   # relative to the repository
  val_pairs: configs/smal_r_val_pairs.txt
  gt: ../shared/data/SMAL_r_train/corres
  licence: >-
    Research-only. SMAL_r (the DUO-FM release of remeshed SMAL animals, Zuffi et al. CVPR 2017) states no
    licence; its shapes come from the SMAL model, whose terms (non-commercial research) are set upstream. The
    data is not shipped with or needed by this package; treat these weights as for non-commercial research.
method: {}
