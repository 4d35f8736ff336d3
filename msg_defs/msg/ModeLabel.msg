# Ground-truth (or annotated) mode of one body at one instant; recorded next to Skeleton3D
# streams in simulated/annotated bags so recognition accuracy can be measured.
std_msgs/Header header
string body_id
string mode
