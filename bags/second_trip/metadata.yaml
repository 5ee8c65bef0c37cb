rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    busenergy_ros.generator: busenergy_ros.synth.generate seed 202 (synthetic 
      plant, not a measurement)
    busenergy_ros.synthetic: 'true'
  duration:
    nanoseconds: 2093601675426
  files:
  - duration:
      nanoseconds: 2093601675426
    message_count: 48156
    path: bag.mcap
    starting_time:
      nanoseconds_since_epoch: 1728983520000000000
  message_count: 48156
  relative_file_paths:
  - bag.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1728983520000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 20937
    topic_metadata:
      name: /velocity
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/TwistStamped
      type_description_hash: 
        RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64
  - message_count: 20937
    topic_metadata:
      name: /powertrain/dc_power
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 2094
    topic_metadata:
      name: /weather/temperature
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Temperature
      type_description_hash: 
        RIHS01_72514a14126ab9f8a9abec974c78e5610a367b59db5da355ff1fb982d5bad4b8
  - message_count: 2094
    topic_metadata:
      name: /weather/pressure
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/FluidPressure
      type_description_hash: 
        RIHS01_22dfb2b145a0bd5a31a1ac3882a1b32148b51d9b2f3bab250290d66f3595bc32
  - message_count: 2094
    topic_metadata:
      name: /weather/humidity
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/RelativeHumidity
      type_description_hash: 
        RIHS01_8687c99b4fb393cb2e545e407b5ea7fd0b5d8960bcd849a0f86c544740138839
  version: 9
