"""The simulated world, pure: vehicle, UGV, deck, sensors, the ArduCopter model, the camera renderer."""
