"""gendp_robot."""
