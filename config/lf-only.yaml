# The LF-only comparator: the same UKF fusing only wheel encoders and the IMU (what a robot has
# when LiDAR and cameras are gone). Use with `mfrpinp groundtruth --config config/lf-only.yaml`.
groundtruth:
  sources: [wheels, imu]
