# The paper as written: Palafox et al. 2019 (Applied Sciences 9(13) 2661).
# Every value is the paper's where it names one; where it names none, the
# choice is marked "(ours)". No extras: no tilt compensation, no outlier
# gating, no filter reset, the raw sonar as the height.
platform_size_m: 1.0            # section 4.1: 1.0 x 1.0 m red platform
camera:                         # tum_simulator's AR.Drone bottom camera
  width: 640
  height: 480
  hfov_deg: 100.0
  mount_body_m: [0.15, 0.0, 0.0]
detection:                      # section 3.2, Algorithm 1: HSV mask, blur, Canny, Hough, polygon, moment centroid
  method: hough
  centroid: moments             # first-order moment of area (biased under perspective)
  split_shaded_sides: false     # the paper's mask keeps every red pixel, box sides included
  track_roi: false              # every frame searched whole, as Algorithm 1 does
  separate_merged: false        # a red thing touching the deck is part of its blob, as Algorithm 1 has it
height:
  source: rangefinder           # section 3.2: Z is known beforehand (the AR.Drone's sonar altitude)
  platform_height_m: 0.5
measurement:
  compensate_tilt: false        # section 3.2: frames tilted beyond a threshold are discarded instead
  max_tilt_deg: 10.0            # (ours) the paper names no threshold
  use_clipped: true             # the paper has no notion of a clipped platform
  rebuild_clipped: false
prediction:                     # section 3.3.2
  enabled: true
  time_step_s: 0.1
  path_time_s: 0.1
  target_index: 1               # the element 0.1 s ahead
  q_model: constant             # eq. 10: Q = 2 I
  q: 2.0
  r: 2.0                        # eq. 10: R = 2 I
  gate_sigma: 0.0
  reset_after_s: 0.0
  frame_jump_m: 0.0
  ride_deck: false              # the filter runs on detections only
  gate_reset_s: 0.0
control:                        # section 3.3.1, eq. 7
  kp_q: 0.7
  kp_t: 0.002
  ki_q: 0.2
  ki_t: 0.002
  tracking_height_m: 4.0        # section 3.1: nominal height 4 m
  climb_mps: 1.0                # section 3.1: takeoff and re-localization climb at 1 m/s
  descent_high_mps: 0.3         # section 3.3.1: 0.3 m/s above 0.7 m ...
  descent_low_mps: 2.0          # ... 2.0 m/s below
  descent_switch_m: 0.7
  deadband_m: 0.0
  descent_full_error_m: .inf    # section 3.3.1: the descent rate does not depend on the error
  descent_hold_error_m: .inf
  descent_backoff_mps: 0.0      # no gate, so no back-off
  descent_backoff_above_m: 0.4  # (unused without a back-off)
mission:                        # section 3.1
  loss_timeout_s: 0.5           # no detection for 0.5 s -> re-localize
  relocalize_follow_s: 0.0      # re-localizing, the UAV climbs where it is
  landing_error_max_m: 0.25     # error above 0.25 m ...
  landing_error_below_m: 0.7    # ... while the sonar reads below 0.7 m -> re-localize
  landing_error_persist_s: 0.0  # at once, in the frame that shows it
cycles:                         # section 4.2.3: land 10 s after takeoff, rest 1 s, 50 attempts
  attempts: 50
  land_after_s: 10.0
  land_after: takeoff
  rest_s: 1.0
