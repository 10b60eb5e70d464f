# Track the embedded template through a recorded sequence (a folder of frames): the warm path.
#   ds-registration pipeline record recordings/walk          # generate the 30-frame walk recording
#   ds-registration pipeline run configs/pipeline_tracking.yaml
# Frame 0 (and any re-initialisation) is meshed and registered with Deep Shells inside the tracking node;
# every other frame deforms the template in its own spectral basis straight onto the points (no meshing),
# so the graph has no meshing node. Reading, fitting and writing run in their own threads and overlap.
# Rerunning after an interruption resumes: finished frames are kept (each written once), the rest are processed.
# configs/pipeline_tracking_meshed.yaml is the earlier graph (Poisson meshing of every frame, Deep Shells warm start).
output: runs/tracking
queue_size: 2
nodes:
  - name: frames
    type: folder_source
    output: clouds
    params: {path: recordings/walk/frames, ground_truth: recordings/walk/ground_truth}
  - name: track
    type: tracking                # point clouds in: frame 0 from scratch, then the warm path; re-initialises on bad quality
    input: clouds
    output: results
    params: {template: embedded}   # weights: auto (by the shapes' spectra: the human set for people) for frame 0 and re-initialisations
  - name: save
    type: frame_sink              # runs/tracking/frames/<frame>/...
    input: results
  - name: summary
    type: summary_sink            # runs/tracking/summary.json
    input: results
