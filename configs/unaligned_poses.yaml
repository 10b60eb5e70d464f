# Overrides for inputs whose poses are not roughly aligned (e.g. SCAPE, or scans in arbitrary orientation
# without a rigid pre-alignment): a feature-guided rigid alignment runs before the non-rigid stages.
#   ds-registration evaluate --dataset scape --weights shipped --config configs/unaligned_poses.yaml
matching:
  rigid_alignment: features
