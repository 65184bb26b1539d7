"""Offline training of the GenDP policy (``gendp-train``); never imported by the service."""
