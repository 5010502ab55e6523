"""The only code that imports pymavlink: connection strings, the autopilot's timeline, telemetry, the link."""
