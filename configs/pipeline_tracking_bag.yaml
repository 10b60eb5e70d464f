# Track the embedded template through a recorded sequence (a ROS 2 MCAP bag; a ROS 1 .bag works the same).
#   ds-registration pipeline record recordings/walk          # generate the 30-frame walk recording
#   ds-registration pipeline run configs/pipeline_tracking_bag.yaml
# No meshing node: the tracking node takes the clouds (see configs/pipeline_tracking.yaml).
# Rerunning after an interruption resumes: finished frames are kept, the rest are processed.
output: runs/tracking_bag
queue_size: 2
nodes:
  - name: frames
    type: bag_source
    output: clouds
    params: {path: recordings/walk/walk_mcap, topic: /points, ground_truth: recordings/walk/ground_truth}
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
