"""Fake hardware at the driver boundary: a Dynamixel serial line and a RealSense driver."""
