# The default scenario: the drone disarmed on the deck, the UGV driving a
# circle at (0.5 m/s, 0.05 rad/s), as in the paper's section 4.2.1/4.2.3.
# Every key is optional; left out, it keeps the simulator's default. This
# file is the built-in defaults but for the horizontal speed limit, the paper's.
world:
  seed: 0
  ugv:
    trajectory: circular      # stationary | linear | circular | square | back_and_forth | random
    v_mps: 0.5
    w_radps: 0.05
    slip_factor: 1.2          # driven radius 12 m instead of v/w = 10 m (paper, section 4.2.1)
    drift_std_mps: 0.02       # slow sideways drift: circles wander (paper, Figure 11)
  platform:
    size_m: 1.0               # paper: 1.0 x 1.0 m red box
    height_m: 0.5             # paper: 0.497 m
  vehicle:
    model: arducopter         # arducopter (GUIDED, fitted to ArduCopter SITL) | first_order (AR.Drone-class lag)
    vmax_xy_mps: 2.0          # the paper's AR.Drone in tum_simulator (ArduCopter's own: WPNAV_SPEED)
    vmax_z_mps: 5.0
  sensors:
    rangefinder_rate_hz: 10.0
    rangefinder_noise_m: 0.02
    accel_noise_mps2: 0.35    # tum_simulator's IMU noise
  wind:
    north_mps: 0.0
    gust_std_mps: 0.0
camera:
  width: 640
  height: 480
  hfov_deg: 100.0             # AR.Drone bottom camera in tum_simulator
  rate_hz: 60.0
  latency_s: 0.03
