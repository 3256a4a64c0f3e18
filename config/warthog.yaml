# Clearpath Warthog (DRIVE dataset, grass). r_w and L from the recording's own configuration,
# mass from the vendor. I_z, C_t and C_alpha are placeholders until `mfrpinp identify` exists.
robot_id: warthog
robot:
  m: 280.0
  r_w: 0.3
  L: 1.08
  I_z: 100.0
  C_t: 400.0
  C_alpha: 600.0
rates:
  wheels_hz: 4.0
  imu_hz: 20.0
  icp_hz: 5.0
replay:
  icp_pos_std_m: 0.05
  icp_yaw_std_rad: 0.02
groundtruth:
  sources: [wheels, imu, icp]
  # The CSV's encoders are de-duplicated held values (~4 Hz): re-fuse the last one while silent.
  hold_wheels: true
ukf:
  sensors:
    # The Warthog's IMU is not level (accel x/y read ~0.1 m/s² at rest): integrating its planar
    # accelerations drifts tens of metres in 30 s without ICP. Fuse the gyro only.
    imu: {fuse: [vyaw]}
    # Encoders arrive at ~4 Hz and ICP at ~4-5 Hz: timeouts must exceed those periods.
    wheels: {timeout_s: 0.6}
    icp: {timeout_s: 1.0}
