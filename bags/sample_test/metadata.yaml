rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    bevdiffloc.cloud_storage: voxel_centres leaf=0.4 half_size=50.0
    bevdiffloc.dataset: bevdiffloc-synth
    bevdiffloc.first_frame: '456'
    bevdiffloc.frames_in_sequence: '1642'
    bevdiffloc.map_frame: map
    bevdiffloc.map_origin: '[0.0, 0.0, 0.0]'
    bevdiffloc.sample_of: test_00
    bevdiffloc.seed: '0'
    bevdiffloc.sequence: test_00
    bevdiffloc.split: test
    bevdiffloc.stamp_ordered: 'true'
  duration:
    nanoseconds: 14900000000
  files:
  - duration:
      nanoseconds: 14900000000
    message_count: 300
    path: sample_test.mcap
    starting_time:
      nanoseconds_since_epoch: 1700378045600000000
  message_count: 300
  relative_file_paths:
  - sample_test.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700378045600000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 150
    topic_metadata:
      name: /points
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/PointCloud2
      type_description_hash: 
        RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5
  - message_count: 150
    topic_metadata:
      name: /ground_truth
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  version: 9
