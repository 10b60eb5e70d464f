# ds_registration default configuration. Every value equals the code default (tests/test_config.py
# checks this); copy this file and change what you need. Eigenvalue-valued constants use the textbook
# Laplacian convention w_ij = 1/2 (cot a + cot b): the Deep Shells reference uses twice that.
# "paper" = Eisenberger et al., Deep Shells, NeurIPS 2020; "reference" = its public implementation.
seed: 0                      # every random choice (subsampling, ARPACK start vectors) derives from it

preprocess:
  target_area: 0.44          # total area after normalisation (reference; paper: sqrt(area) = 2/3)
  num_eigenpairs: 510        # Laplace-Beltrami eigenpairs (reference: refinement to k=499 uses k+8)
  eigensolver: sliced        # "sliced" spectrum slicing (fast, exact) or "eigsh" (plain scipy baseline)
  shot_radius: 0.05          # SHOT support radius / sqrt(total area) (reference; paper: 5% of diameter)
  shot_min_neighbours: 5     # fewer neighbours give a zero descriptor (reference)
  shot_lrf_weight: linear    # LRF weights r - d (published SHOT) or "reference_quirk" r - d^2 (reference)
  shot_area_weighted: true   # weight neighbours by vertex area (robust to sampling density); reference: counts
  on_components: largest     # several connected components: largest | fail | keep
  on_non_manifold: warn      # edges shared by more than two faces: warn | fail

cache:
  enabled: true              # store preprocessing results on disk, keyed by a content hash
  directory: ""              # "" = $DS_REGISTRATION_CACHE, else ~/.cache/ds_registration
  max_gigabytes: 10          # least recently used entries deleted above this size (0: no limit)

features:
  num_eigenpairs: 200        # spectral basis of the feature filter (reference)
  num_cosines: 16            # cosine terms j = 0..15 of the spectral filter (reference)
  out_channels: 120          # learned feature dimension (reference)
  frequency_range: 25000.0   # T, textbook units (reference 5e4 in its 2x units; paper 2e4)
  nonlinearity: false        # reference: none; paper: a nonlinearity h
  untrained: shot_spectral   # features without weights: SHOT low-passed in the spectral basis, raw "shot", or "wks"

matching:
  schedule: [6, 7, 8, 10, 12, 14, 17, 21]  # OT-shell levels k (reference: 8 log-spaced values 6..21)
  test_schedule: [6]         # OT-shell levels at test time (reference: one level at k = 6)
  init_xyz_weights: [0.0, 0.5]  # candidate weights of coarse geometry in the initial matching; lowest energy wins
  warm_prior_weight: 2.0     # warm start (tracking): weight of the previous pairs' positions in the initial cost
  selection_points: 1500     # subsample on which the candidates' OT-shells energies are compared
  rigid_alignment: search    # "search": candidate poses (any relative pose; see matching/global_stage.py), "features": one feature-guided pose, "none": poses aligned
  prune_margin: 0.25         # global search: candidates whose initial feature cost exceeds the best by this (relative) are dropped
  finalists: 4               # global search: the best starts of different basins run to the end; the features decide
  runoff_points: 2500        # the finalists' initial plan and OT level run on this many farthest points (refinement: all)
  runoff_k: 60               # the finalists race through the refinement up to this k; only the winner goes on to refinement.k_max
  half_fusion: true          # try the winner with half of the body from a disagreeing runner-up (matching/fusion.py)
  turned_half_repair: true   # a map whose feature-cost ratio exceeds turned_half_ratio: try each half of the source turned round
  turned_half_ratio: 1.4     # (human set) right maps of people reach 1.60, parts turned round 1.46-1.78
  turned_half_margin: 0.05   # below the verdict's ratio limit the repaired map must agree this much better with the features
  fusion_agreement: 0.8      # runners-up whose map agrees with the winner's on more of the area are not tried
  fusion_margin: 0.1         # a fused map replaces the winner when its feature cost is lower by this (relative)
  fusion_runoff_margin: 0.06 # tried only when the run-off's winner leads by less (near-tied basins); 1 = always
  reanchor_keep: [0.5, 0.7] # re-anchoring (matching/reanchor.py): one race per fraction of the most consistent geodesic landmarks kept as anchors; [] = off
  reanchor_landmarks: 64 # farthest-point landmarks of the re-anchoring
  reanchor_points: 1000  # the re-anchored races' plan and OT level run on this many farthest points (refinement: all)
  reanchor_margin: 0.0 # a re-anchored map replaces the winner when its feature cost is lower by this (relative)
  reanchor_judge: descriptors # the repairs' maps compared by the low-passed SHOT, which keeps the side the trained features lose, or by the learned features ("features")
  limb_swaps: 4 # limb-swap races (matching/limb_swap.py): this many twin pairs of extremities raced exchanged; 0 = off
  limb_swap_weights: animals # "animals": with the shipped animal set only (people's limbs: the re-anchoring); "any"
  second_feature_set: true # a shipped set with a second feature file (animals): register with each, keep the map with fewer stretched edges
  upright_rescue_weight: 60.0 # no finalist keeps orientation (features that confuse left and right): the feature-guided pose races again with this weight on the coarse geometry; 0 = off
  sigma: 0.1                 # log K = -D / (2 sigma^2), D normalised by its mean (reference)
  sinkhorn_iterations: 3     # row/column projections per OT level (reference; paper: 10)
  feature_sinkhorn_iterations: 10  # projections for the initial feature matching
  marginals: area            # "uniform" (reference) or "area" (paper; robust to vertex density)
  fac_spec: 0.3              # spectral channel weight of the product embedding, OT stage (reference)
  fac_norm: 0.025            # normal channel weight of the product embedding, OT stage (reference)
  ridge: 1.0e-06             # ridge on the stacked least squares (reference: unregularised float32)
  max_points: 6000           # farthest-point subsample for the dense OT above this size (reference)
  memory_budget_mb: 512.0    # bound on the dense OT kernel memory; rows are processed in chunks above it

refinement:
  enabled: true              # hard-assignment smooth shells after the OT stage (reference)
  levels: 40                 # number of levels (reference)
  k_min: 6                   # first spectral resolution (reference)
  k_max: 499                 # last spectral resolution (reference; paper: 500)
  fac_spec: 0.25             # spectral channel weight, refinement (reference)
  fac_norm: 0.04             # normal channel weight, refinement (reference)
  exact_search_max_k: 6      # exact nearest neighbours up to this k; above, search the partner's neighbourhood
  local_candidates: 24       # surface neighbours searched per point above exact_search_max_k
  final_transport: 0.25      # last level: pairs from a transport plan over the candidates at this temperature (0: nearest)

quality:                     # the verdict on every result (matching/quality.py)
  min_chirality: 0.75        # below: the map reverses orientation on over 12 % of the surface (mirrored body or limbs)
  max_stretched_edges: 0.1   # above this fraction of source edges stretched > 2x: torn (wrong parts matched)
  max_cycle_error: 0.1       # above this mean source -> target -> source distance / sqrt(area): inconsistent maps
  max_stretched_region: 0.09 # above this area fraction in one connected patch of edges stretched > 1.5x: a part slid or torn (right maps: people <= 0.065, SMAL_r validation pairs <= 0.059)
  max_animal_stretched_region: 0.2 # the same with the animal set: species' proportions differ (76 SMAL_r pairs: right maps <= 0.16)
  max_short_seam: 0.3        # animal set: above this length (over sqrt(area)) of source edges whose images land > 0.10 sqrt(area) apart: a leg on its twin (SMAL_r right maps <= 0.23, such swaps 0.21-0.56; not for point-cloud scans, whose Poisson meshes join touching parts)
  max_torn_seam: 0.05        # above this length (over sqrt(area)) of source edges whose images land > 0.15 sqrt(area) apart: the map jumps along a seam (a half turned round; right maps: 0, one 0.015)
  max_feature_cost: 0.6      # above this fraction of chance: the descriptors barely tell the parts apart, the global pose is a guess (right maps: people <= 0.27, animals <= 0.45)
  max_feature_cost_ratio: 1.65  # human set chosen by auto: the map's feature cost over the best initial plan's (right maps <= 1.61)
  min_basin_margin: 0.0      # > 0: the best start that ended in another basin must agree this much worse with the features (reported; off)
  min_rescue_margin: 0.05    # a map of the upright rescue (every start ended mirrored) must agree better with the features than the mirrored runner-up by this (relative)
  min_limb_swap_margin: -0.01 # twin limbs exchanged (a race the chirality rule refused) may agree better with the features by at most 1 %
  min_global_margin: 0.0     # below this relative feature-cost margin of the run-off's winner over the runner-up: ambiguous pose
  min_partial_margin: 0.05   # partial scans: the winning fit's score must beat another basin's by this fraction (else: ambiguous pose)
  min_explained_fraction: 0.84  # partial scans: fraction of the scan's points the deformed template must explain
  max_partial_feature_cost: 0.20  # partial scans, human set: the deformed template's descriptors against the template's (of chance; right fits 0.05-0.18, wrong 0.21-0.30)

remesh:
  target_vertices: 5000      # the unified resolution scans and templates meet at
  irregular_inputs: false    # remesh irregularly sampled inputs internally, maps carried back (see README)
  anisotropy_threshold: 3.0  # 90th/10th percentile ratio of vertex areas that counts as irregular
  min_hole_edges: 12         # holes of at least this many boundary edges are closed before matching (a fan to the centroid), maps carried back; 0 = never

scan:
  poisson_depth: 8           # Open3D Poisson octree depth: 2^depth cells across the object
  density_quantile: 0.02     # lowest-density Poisson vertices trimmed (open parts of the scan)
  prealign: ransac           # template-to-scan rigid step: "ransac" (FPFH), "fgr", or "none" (poses known)
  min_overlap: 0.5           # fraction of the aligned template that must lie near the scan
  partial: auto              # auto: a scan seen from one side (scan mesh vector area / area > 0.15) takes the partial path; always, never
  mesh_vertices: 8000        # a point-cloud scan's mesh for registration (register, batch, meshing node); 5000 -> 8000: 16 FAUST_r scans 2.51 -> 2.31 (docs/global_matching.md, sessions 16-17)
  partial_completion: true   # a one-sided partial scan completed by the fitted template where no camera saw it, then the complete path (scan/completion.py); false: the partial fit alone
  partial_articulated: true  # a partial scan's fit first turns the template's limbs about their joints onto the scan (scan/articulated.py; human templates); false: rigid starts alone
  support_planes: remove     # remove: a point cloud loses planes far flatter than the template (floor, walls, a table) before meshing; keep: a flat object

adaptation:
  steps: 0                   # test-time adaptation: Adam steps of the unsupervised loss on the pair itself (0 = off; needs weights)
  learning_rate: 0.0001      # Adam step size of the adaptation
  samples: 1000              # vertices drawn per shape per adaptation step

tracking:
  warm_start: true           # start each frame from the previous frame's result; false: every frame from scratch
  reinit_every: 0            # also register from scratch every N frames (0: only when quality drops)
  min_fitness: 0.8           # re-initialise below this fraction of template vertices near the scan
  max_residual: 0.02         # re-initialise above this median residual / sqrt(scan area)
  max_cycle_error: 0.05      # re-initialise above this mean template->scan->template error / sqrt(template area)
  max_stretched_edges: 0.03  # re-initialise above this fraction of template edges stretched > 2x (a torn, mismatched limb)
  # point-cloud frames: the warm path (matching/basis_icp.py, docs/tracking.md), the template deformed in its own basis
  k_max: 500                 # finest spectral resolution of the warm fit (template eigenvectors)
  velocity_gain: 1.0         # constant-velocity prediction of the next state, damped (0: start from the last state)
  normals: auto              # "auto": the cloud's own normals when it has them, else Open3D's; "estimate": always Open3D's
  normal_weight: 0.1         # weight of the normals in the matching space, x sqrt(template area)
  smoothness: 0.05           # damping of the high frequencies of the deformation
  prior_weight: 0.0          # pull of the predicted coefficients (0: none)
  max_distance_start: 0.2    # robust cut-off of the first iteration, x sqrt(template area)
  max_distance_end: 0.02     # robust cut-off of the last iteration, x sqrt(template area)
  backward_points: 4000      # frame points voting for template vertices per iteration (more: slower, a little more accurate)
  query_eps: 0.5             # nearest neighbours within (1 + eps) of the nearest (0: exact; measured 17 % faster, error +0.03 x100)
  min_explained: 0.85        # re-initialise below this fraction of frame points on the deformed template
  max_point_residual: 0.005  # re-initialise above this median point-to-template distance / sqrt(area)
  max_folded_faces: 0.08     # re-initialise above this fraction of template faces folded over
  max_torn_edges: 0.08       # re-initialise above this fraction of template edges stretched > 2x (another body shape stretches some)
