# The project's best (config/default.yaml), set up to fly ArduPilot's ArduCopter SITL with its ship
# simulation as the moving deck (config/ardupilot/README.md; `sitl-mock demo --ardupilot BINARY`).
# The ship's deck is at ground level: no jump of the rangefinder at its edge.
extends: default
detection:
  split_shaded_sides: false            # a deck at ground level has no shaded sides to split off; with the split,
                                       # an axis-aligned deck was missed in many frames (issue "The detector on
                                       # real imagery" fixes the split itself)
height:
  platform_height_m: 0.0
control:
  v_max_mps: 8.0                       # ArduCopter's airframe (WPNAV_SPEED 10 m/s), not the AR.Drone's 2 m/s:
                                       # a deck at 4 m/s cannot be caught at 2 (real SITL, ship at 4 m/s on a
                                       # 100 m circle: 0 of 3 at 2 m/s, 3 of 3 at 8 m/s)
service:
  link:
    connect: tcp:127.0.0.1:5760        # SERIAL0: the SITL waits for this client before it starts
  camera:
    source: sim:127.0.0.1:5600         # sitl-mock attach's frame stream
  log:
    folder: logs/ardupilot
