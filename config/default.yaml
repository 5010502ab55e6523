# The project's best configuration. Same control law as the paper (section
# 3.3.1, eq. 7) and the same estimator structure (section 3.3.2), with
# robustness added where the paper's pipeline is fragile. Differences from
# config/paper.yaml are marked "(differs)".
platform_size_m: 1.0            # section 4.1
camera:                         # tum_simulator's AR.Drone bottom camera
  width: 640
  height: 480
  hfov_deg: 100.0
  mount_body_m: [0.15, 0.0, 0.0]
detection:                      # section 3.2, measured in sitl_mock.lab.bench_detection
  method: contours              # (differs) contours + approxPolyDP, as the authors' published code; 25 % faster than Hough
  centroid: diagonals           # (differs) the diagonals' crossing: the true image of the deck centre under perspective
  split_shaded_sides: true      # (differs) drop the darker box sides joined to the top in oblique views
  track_roi: true               # (differs) search near the last detection first (sitl_mock.lab.bench_detection)
  separate_merged: true         # (differs) a deck joined in the image to a red tarp is cut from it (bench_markers tarps)
height:
  source: fused                 # (differs) tilt-corrected rangefinder, aware of the deck's edge
  platform_height_m: 0.5
measurement:
  compensate_tilt: true         # (differs) rotate the ray by roll and pitch instead of discarding (section 3.2)
  max_tilt_deg: 30.0
  use_clipped: false            # (differs) no position from the visible part's centroid of a clipped platform ...
  rebuild_clipped: true         # (differs) ... but its centre rebuilt from the corners still in view
prediction:                     # section 3.3.2
  enabled: true
  time_step_s: 0.1
  path_time_s: 0.1
  target_index: 0               # (differs) chase the deck where it is: with the velocity fed forward, the paper's
                                # point 0.1 s ahead makes the UAV lead the deck by 0.1-0.15 s; lockstep, 5
                                # attempts, seed 1, touchdown error at (0.7, 0.07) 0.086 -> 0.032 m, at (1.0, 0.1)
                                # 0.133 -> 0.047 m (docs/design-notes.md)
  q_model: white_noise          # (differs) filterpy's discrete white-noise acceleration model, scaled by dt
  q: 0.5                        # acceleration variance, m^2/s^4
  r: 0.01                       # (differs) measurement variance, m^2 (about 0.1 m std)
  gate_sigma: 4.0               # (differs) reject outliers beyond 4 sigma
  reset_after_s: 1.0            # (differs) re-initialise on re-acquisition after a 1 s loss
  frame_jump_m: 0.5             # (differs) the EKF frame stepped (a GPS glitch, a reset): move the estimate with it
  ride_deck: true               # (differs) on the deck its motion is the UAV's own: the takeoff starts with the deck's
  gate_reset_s: 0.3             # (differs) every measurement gated out for 0.3 s: the estimate ran away, start again
control:                        # section 3.3.1, eq. 7: the paper's law and gains
  kp_q: 0.7
  kp_t: 0.002
  ki_q: 0.2
  ki_t: 0.002
  tracking_height_m: 4.0
  climb_mps: 1.0
  descent_high_mps: 0.3
  descent_low_mps: 2.0
  descent_switch_m: 0.7
  deadband_m: 0.0
  integral_zone_m: 0.3          # (differs) integrate only errors under 0.3 m: the 1-1.4 m the deck gains during the
                                # takeoff, integrated, overshot by 0.6 m and took 5 s to unwind; lockstep, 5
                                # attempts, seed 1, tracking MAE at (0.7, 0.07) 0.089 / 0.084 -> 0.025 / 0.020 m
  feed_forward: true            # (differs) the deck's estimated velocity fed forward, the PI on what is left: at
                                # (0.7, 0.07) lockstep, 10 attempts, touchdown error 0.22 -> 0.08 m (docs/design-notes.md)
  descent_full_error_m: 0.15    # (differs) the landing descends at full rate only within 0.15 m of the centre,
  descent_hold_error_m: 0.3     # slowed to a hold at 0.3 m: on the square path every corner ran the UAV off the deck
  descent_backoff_mps: 0.5      # (differs) at the hold below the whole-deck height, climb instead: random paths,
                                # lockstep, 51 attempts, 47 -> 51 landed (docs/design-notes.md)
  descent_backoff_above_m: 0.4  # (differs) begun only 0.4 m or more above the deck: lower, a climb comes too late
mission:                        # section 3.1
  loss_timeout_s: 0.5
  relocalize_follow_s: 3.0        # (differs) re-localizing, fly on at the deck's estimate for 3 s: a UAV that
                                  # stops loses a deck at 4 m/s out of its view in a second
  landing_error_max_m: 0.35       # (differs) abort below 0.7 m if off by more than this: the paper's 0.25 m,
                                  # checked against this project's unbiased measurement, aborts landings that end
                                  # well inside the deck (measured: docs/design-notes.md); 0.35 m keeps 0.15 m to
                                  # the deck's edge (half side 0.5 m)
  landing_error_below_m: 0.7
  landing_error_persist_s: 0.1    # (differs) only an error that lasts 0.1 s (6 frames) aborts: single-frame
                                  # outliers of a clipped deck 0.5 m below the camera aborted landings whose
                                  # true error was 0.21 m (docs/design-notes.md)
  final_descent: true             # (differs) below the height where the whole deck fits in the view (0.73 m
                                  # aligned, 0.96 m at 45 deg with this camera), losing sight is expected: fly the
                                  # deck's estimate down, abort only on evidence (no contact in time, the
                                  # rangefinder on the ground); on ArduCopter SITL the 0.5 s loss rule climbed off
                                  # the deck in 7 of 7 contacts
  final_contact_margin_s: 1.5
  final_vertical_accel_mps2: 1.0  # (differs) the contact's expected time counts ArduCopter's WPNAV_ACCEL_Z (100
                                  # cm/s^2: the last 0.7 m take 0.92 s, not 0.35 s; PX4 is at least as quick) and
  final_gate_wait_max_s: 2.0      # waits, up to 2 s, while the gate holds the descent: the beyond_paper sweep's
                                  # deadline aborts, 0.24-0.53 m above the deck (docs/sweeps/beyond_paper-discussion.md)
  touchdown_range_m: 0.15         # the rangefinder's height above the skids (0 here) plus a margin
  gps_loss_descent_mps: 1.0       # (ours) the GPS lost in the air: land at once, at 1 m/s or faster above 0.7 m; the
                                  # EKF dead-reckons about 7 s before its failsafe lands where it is (real SITL: 8.2 s)
  ekf_loss_attitude_landing: true # (ours) the EKF lost in the air (no horizontal position, or variances at the failsafe's
                                  # 0.8): land at once on attitude targets from the camera in GUIDED_NOGPS, where
                                  # ArduCopter's EKF failsafe takes no action; else its LAND, 1 s later, comes down
                                  # without a position 6 m off the deck (docs/faults.md)
  touchdown_hold_position: true   # (ours) riding the deck, each setpoint also holds the vehicle where it is
                                  # (ArduCopter: BODY_NED position offset 0): with velocity only, GUIDED's position
                                  # target ran ahead of the carried vehicle on a turning or accelerating deck and the
                                  # lean target wound up past 15 deg, so the land detector never agreed (16 of the
                                  # beyond_paper sweep's first 1522 attempts climbed off the deck). From the final
                                  # descent's start, so GUIDED's change of submode (which sets its velocity
                                  # integrator to the acceleration demanded then) is not in the contact's transient
cycles:                         # section 4.2.3
  attempts: 50
  land_after_s: 10.0
  land_after: takeoff
  rest_s: 1.0
service:                        # the flight service around the core (companion run); not in the paper
  link:                         # MAVLink to the autopilot
    connect: tcp:127.0.0.1:5760 # pymavlink form; --connect overrides it
    autopilot: auto             # auto (the HEARTBEAT's autopilot field), ardupilot or px4 (config/px4.yaml)
    component_id: 191           # MAV_COMP_ID_ONBOARD_COMPUTER: operator signals are addressed to it
    setpoint_rate_hz: 20.0      # velocity setpoints resent at this rate while in control (>= 10)
    setpoint_hold_s: 0.5        # a setpoint older than this is replaced by a stop
    heartbeat_timeout_s: 5.0    # no autopilot heartbeat for this long: stop commanding, reconnect (MAVLink's
                                # heartbeat protocol: on radio links, lost after 4 or 5 missed 1 Hz heartbeats)
    connect_timeout_s: 60.0     # give up (exit 1: systemd restarts the service) after this long
  camera:
    source: sim:127.0.0.1:5600  # --camera overrides it; a device, file, URL, gst: pipeline or sim:
    width: 640                  # asked of a device (section 4.1: the AR.Drone's bottom camera)
    height: 480
    fps: 60.0
    latency_s: 0.0              # exposure to arrival of a real camera, taken off its arrival stamp
  safety:
    hold_mode: BRAKE            # the safe state when the service gives up control: BRAKE, LOITER or LAND, never RTL
    camera_hold_after_s: 3.0    # no frames for this long in flight: hold and report
    battery_low_pct: 20.0       # land on the platform if in view, else hold; no takeoff below it
    operator_system_ids: [255]  # who may send takeoff/land/abort (a filter against accidents; anyone can claim 255)
    operator_component_ids: [190]
  log:
    folder: logs                # one CSV per flight; --log-dir overrides it
    max_bytes_per_flight: 50000000
    max_total_bytes: 500000000  # the oldest flights are deleted to stay under this
    record_max_bytes: 2000000000  # --record: frames and telemetry
    health_period_s: 600.0      # a "health:" line this often: asyncio tasks, memory, frames (a count that grows leaks)
