"""sitl_mock: MAVLink mock autopilot, ground vehicle and downward camera simulator."""
