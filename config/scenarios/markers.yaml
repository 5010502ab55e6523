# The deck with its two AprilTag 36h11 tags (for config/markers.yaml), on the paper's circle at (0.7 m/s, 0.07 rad/s).
world:
  vehicle:
    vmax_xy_mps: 2.0       # the AR.Drone's limit, as the paper flew
  ugv:
    trajectory: circular
    v_mps: 0.7
    w_radps: 0.07
  platform:
    markers: true
