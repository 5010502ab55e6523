# Random driving: segments of random speed and yaw rate lasting U(0, 10) s.
world:
  ugv:
    trajectory: random
    v_mps: 0.7
    w_radps: 0.1
