# Random driving: segments of random speed and yaw rate lasting U(0, 10) s.
world:
  vehicle:
    vmax_xy_mps: 2.0          # the paper's AR.Drone (tum_simulator)
  ugv:
    trajectory: random
    v_mps: 0.7
    w_radps: 0.1
