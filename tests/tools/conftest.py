import pytest

from velheal.models.logio import load_vehicle


@pytest.fixture(scope="module")
def equinox():
    return load_vehicle("chevrolet_equinox")
