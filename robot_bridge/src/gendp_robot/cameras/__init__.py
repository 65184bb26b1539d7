"""RealSense RGBD capture behind a small driver interface."""
