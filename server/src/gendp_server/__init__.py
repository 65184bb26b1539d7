"""gendp_server."""
