"""gendp_sim."""
