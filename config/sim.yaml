# The project's best (config/default.yaml), set up to fly the simulator (sitl_mock):
# `make demo` uses it. Only the service's settings differ; the core is default's.
extends: default
service:
  link:
    connect: tcp:127.0.0.1:5760        # sitl-mock's first MAVLink port
  camera:
    source: sim:127.0.0.1:5600         # sitl-mock's camera frame stream
  log:
    folder: logs/sim
