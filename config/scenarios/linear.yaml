# Section 4.2.1's linear path: 0.5 m/s straight ahead.
world:
  ugv:
    trajectory: linear
    v_mps: 0.5
