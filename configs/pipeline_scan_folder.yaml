# Register the embedded template to every scan in a folder, each on its own (no tracking).
#   ds-registration pipeline run configs/pipeline_scan_folder.yaml
output: runs/scans
queue_size: 2
nodes:
  - name: scans
    type: folder_source           # .ply / .pcd / .npy point clouds, natural sort order
    output: clouds
    params: {path: recordings/walk/frames, ground_truth: recordings/walk/ground_truth}
  - name: mesh
    type: meshing
    input: clouds
    output: meshes
  - name: rigid
    type: rigid_icp               # FPFH + RANSAC + point-to-plane ICP, template -> scan
    input: meshes
    output: aligned
    params: {template: embedded}
  - name: register
    type: deep_shells
    input: aligned
    output: results
    params: {template: embedded}   # weights: auto (chosen by the shapes' spectra: the human set for people), as registration_deep_shells
    on_error: skip                # a scan that fails is logged and left out; the others go on
  - name: save
    type: frame_sink
    input: results
  - name: summary
    type: summary_sink
    input: results
