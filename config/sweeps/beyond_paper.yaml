# Beyond the paper: the project's best configuration (default) on every UGV path, at speeds up to
# 1.5 m/s (the paper flew 0.5 and 0.7 m/s on a circle), in wind with gusts, with camera and link
# latency and sensor noise around the simulator's nominal values.
#   sitl-mock sweep run beyond_paper --out beyond_paper.parquet
#   sitl-mock sweep report beyond_paper.parquet --out docs/sweeps/beyond_paper
# Each attempt: one take-off from the deck, the land signal 10 s after the take-off, touchdown.
attempts: 2000
seed: 1
cycle:
  land_after_s: 10.0
  land_after: takeoff
max_sim_s: 60.0
conditions:
  config: default
  path: {choice: [linear, circular, square, back_and_forth, random]}
  v_mps: {uniform: [0.1, 1.5]}
  w_radps: {uniform: [0.02, 0.15]}       # circle radius 1.2 v / w (wheel slip); square: the turn rate
  wind_speed_mps: {uniform: [0.0, 3.0]}
  wind_from_deg: {uniform: [0.0, 360.0]}
  gust_std_mps: {uniform: [0.0, 0.8]}
  camera_latency_s: {uniform: [0.03, 0.10]}
  link_latency_s: {uniform: [0.01, 0.05]}
  camera_noise_std: {uniform: [2.0, 8.0]}
  sensor_noise_scale: {uniform: [0.5, 2.0]}
