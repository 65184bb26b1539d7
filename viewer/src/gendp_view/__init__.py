"""gendp_view: live view in rerun."""
