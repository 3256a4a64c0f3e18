"""The optional ROS 2 side of mfrpinp: CDR conversion, the rmw_zenoh wire format, the bridge.

Nothing here is imported by the core system unless ``ros.enabled`` is set, a rosbag2 file is
replayed or an MCAP file is recorded: :mod:`rosbags` (CDR, type hashes, bags) is only needed
then. Modules:

- :mod:`mfrpinp.ros.cdr`: our schema messages <-> ``sensor_msgs/Imu``, ``nav_msgs/Odometry``,
  ``sensor_msgs/JointState`` as CDR bytes (through rosbags' typestore, never hand-written CDR).
- :mod:`mfrpinp.ros.rmw_zenoh`: rmw_zenoh key expressions, RIHS01 type hashes, the 33-byte
  attachment and the ``@ros2_lv`` liveliness token keys.
- :mod:`mfrpinp.ros.bridge`: the in/out bridge the sensors and inference services use.
"""
