# Parameters of skeleton_ingest (ros2 run ocr_nodes skeleton_ingest --ros-args --params-file ...)
# Ranges are in the parameter descriptors (ros2 param describe); out-of-range values are
# refused at start-up (exit 2) and at run time. max_abs_coordinate, min_confidence,
# min_interval, max_clock_jump and max_bodies are GateConfig's defaults (core/tracking/skeleton.py)
/**:   # any node that loads this file, in any namespace (-r __ns:=/lab1)
  ros__parameters:
    side: r                    # arm to model: r or l
    hand_joint: hand           # distal arm joint: hand, or wrist for trackers without hands
    up: [0.0, 0.0, 1.0]        # upward vertical of the tracker frame (gravity along -up)
    marker_topic: ""           # MarkerArray skeleton topic (Azure Kinect style); "" = off
    marker_joint_map: [""]     # "id:name" entries; [""] = Azure Kinect Body Tracking ids
    marker_id_stride: 100      # marker id = body_id * stride + joint id
    max_abs_coordinate: 50.0   # m; farther coordinates are implausible and dropped
    min_confidence: 0.1        # joints tracked with lower confidence are dropped
    min_interval: 0.0          # s; frames of one body closer than this are bursts, dropped
    max_clock_jump: 5.0        # s; a frame further from its body's clock is rejected;
                               #    3 frames in a row that follow each other restart the body
    max_bodies: 32             # bodies held at once; frames of more are refused (WARN)
    body_timeout: 5.0          # s; a body unseen this long is forgotten, its topics destroyed
    joint_naming: model        # model (r_shoulder_z, ...) or ros4hri (r_y_shoulder_<id>, ...)
    input_queue_depth: 5       # skeleton subscription depth
    input_reliable: false      # true (with a large depth) to replay bags without loss
    diagnostics_period: 1.0    # s between /diagnostics messages
