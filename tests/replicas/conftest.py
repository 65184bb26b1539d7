"""Replica tests reuse the e2e server subprocess fixture."""

from tests.e2e.server_fixture import server_factory  # noqa: F401
