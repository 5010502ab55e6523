# The project's best (config/default.yaml), set up for a PX4 flight controller: PX4's onboard MAVLink link
# (its companion port sends to UDP 14540; on a serial TELEM port use --connect /dev/ttyAMA0,921600).
# Only the link differs; the core is default's. README "A PX4 drone" lists the PX4 parameters to check.
extends: default
service:
  link:
    autopilot: px4
    connect: udpin:0.0.0.0:14540
