"""gendp_robot: the ALOHA bridge (RealSense capture, ViperX/WidowX arms over Dynamixel,
ChArUco calibration, teleoperated recording, safe 50 Hz execution). Never imports torch.

Entry point: ``gendp-robot`` (:mod:`gendp_robot.cli`). Fakes at the driver boundary:
:mod:`gendp_robot.fake`.
"""
