# A harder day than the paper's: 2 m/s mean wind from the south-west with gusts.
world:
  vehicle:
    vmax_xy_mps: 2.0          # the paper's AR.Drone (tum_simulator)
  ugv:
    trajectory: circular
  wind:
    north_mps: 1.4
    east_mps: 1.4
    gust_std_mps: 0.8
    gust_tau_s: 3.0
