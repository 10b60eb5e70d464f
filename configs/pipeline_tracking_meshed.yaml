# Track the embedded template through a recorded sequence (a folder of frames), meshing every frame (the earlier path).
#   ds-registration pipeline record recordings/walk          # generate the 30-frame walk recording
#   ds-registration pipeline run configs/pipeline_tracking_meshed.yaml
# Rerunning after an interruption resumes: finished frames are kept, the rest are processed.
output: runs/tracking_meshed
queue_size: 2
nodes:
  - name: frames
    type: folder_source
    output: clouds
    params: {path: recordings/walk/frames, ground_truth: recordings/walk/ground_truth}
  - name: mesh
    type: meshing                 # Poisson + cleanup + remesh to scan.mesh_vertices
    input: clouds
    output: meshes
  - name: track
    type: tracking                # frame 0 from scratch, then warm starts; re-initialises on bad quality
    input: meshes
    output: results
    params: {template: embedded}   # weights: auto (by the shapes' spectra: the human set for people) for frame 0 and re-initialisations
  - name: save
    type: frame_sink              # runs/tracking/frames/<frame>/...
    input: results
  - name: summary
    type: summary_sink            # runs/tracking/summary.json
    input: results
