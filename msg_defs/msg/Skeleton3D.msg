# One frame of a 3D skeleton track of one person (the native input stream of ocr_nodes).
#
# header.stamp    time of the measurement (not of publication)
# header.frame_id frame of `positions` (a tracker/world frame; the nodes compute the body
#                 frame from the shoulders/torso, thesis sec. 3.2)
std_msgs/Header header

# Stable identifier of the tracked person ("0", "alice", ...); any text. Topics derived
# from this body are namespaced humans/bodies/<name>/, <name> = the id itself when it is
# letters and digits starting with a letter (at most 32, not "b" + digit), "b" + the id
# when it starts with a digit ("0" -> "b0"), else a readable prefix + "_" + 12 hex digits of its SHA-256
# (ocr_nodes.ros.params.topic_safe; the nodes log each mapping).
string body_id

# Joint names, REP-155 style: r_shoulder, r_elbow, r_wrist, r_hand, l_shoulder, l_elbow,
# l_wrist, l_hand, neck, head, torso, pelvis, ...  Same length as `positions`.
string[] joint_names

# Joint positions in metres, in header.frame_id.
geometry_msgs/Point[] positions

# Per-joint tracking confidence in [0, 1]; empty means unknown (all joints trusted).
float32[] confidences
