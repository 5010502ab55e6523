"""The simulator on the wire: the MAVLink server, the frame stream and the real-time runner."""
