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
service:
  link:
    connect: tcp:127.0.0.1:5760        # SERIAL0: the SITL waits for this client before it starts
  camera:
    source: sim:127.0.0.1:5600         # sitl-mock attach's frame stream
  log:
    folder: logs/ardupilot
