rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    busenergy_ros.generator: busenergy_ros.synth dyno_run seed 778 (synthetic 
      plant, not a measurement)
    busenergy_ros.synthetic: 'true'
  duration:
    nanoseconds: 1063904000000
  files:
  - duration:
      nanoseconds: 1063904000000
    message_count: 42560
    path: bag.mcap
    starting_time:
      nanoseconds_since_epoch: 1728891000000000000
  message_count: 42560
  relative_file_paths:
  - bag.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1728891000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 10640
    topic_metadata:
      name: /motor/speed
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 10640
    topic_metadata:
      name: /motor/torque
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 10640
    topic_metadata:
      name: /powertrain/dc_power
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 10640
    topic_metadata:
      name: /dyno/wheel_power
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  version: 9
