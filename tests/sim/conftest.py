"""Session fixtures for the sim tests. They live here (not in a module the tests import) because pytest
keeps one cache per fixture definition: a session fixture imported into two test modules would be
built, and its MJX step compiled, twice."""

import pytest

from tests.sim.env_fixtures import Compiled
from unitac_jax.sim import make_env


@pytest.fixture(scope="session")
def usb_sensing():
    """insert_usb with tactile and cameras on (the default config), batched reset/step compiled once."""
    return Compiled(make_env("insert_usb"))
