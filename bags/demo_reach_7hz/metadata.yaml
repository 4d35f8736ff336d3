rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 29857142857
  files:
  - duration:
      nanoseconds: 29857142857
    message_count: 420
    path: demo_reach_7hz.db3
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 420
  relative_file_paths:
  - demo_reach_7hz.db3
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 210
    topic_metadata:
      name: /skeleton
      offered_qos_profiles: []
      serialization_format: cdr
      type: ocr_msgs/msg/Skeleton3D
      type_description_hash: 
        RIHS01_05b9218f8d04e0dd5a272f469877a766307d60e106ced86f9d12e8fb85b52da9
  - message_count: 210
    topic_metadata:
      name: /skeleton/ground_truth
      offered_qos_profiles: []
      serialization_format: cdr
      type: ocr_msgs/msg/ModeLabel
      type_description_hash: 
        RIHS01_898560ea12a7696294cde0ec36b57ecd2f56448bdc7b56675ca7237a1f8c27cb
  version: 9
