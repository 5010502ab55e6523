"""Companion-computer program: lands a multicopter on a moving platform."""
