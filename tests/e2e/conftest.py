"""e2e fixtures: a real server subprocess (see :mod:`tests.e2e.server_fixture`)."""

from tests.e2e.server_fixture import server_factory, small_checkpoint  # noqa: F401
