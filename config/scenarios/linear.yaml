# Section 4.2.1's linear path: 0.5 m/s straight ahead.
world:
  vehicle:
    vmax_xy_mps: 2.0          # the paper's AR.Drone (tum_simulator)
  ugv:
    trajectory: linear
    v_mps: 0.5
