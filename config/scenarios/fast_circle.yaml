# The paper's demanding life-long condition (Table 2): (0.7 m/s, 0.07 rad/s).
world:
  vehicle:
    vmax_xy_mps: 2.0          # the paper's AR.Drone (tum_simulator)
  ugv:
    trajectory: circular
    v_mps: 0.7
    w_radps: 0.07
