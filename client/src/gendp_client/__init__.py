"""gendp_client."""
