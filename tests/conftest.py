"""Shared pytest fixtures: the default parameter set and the 3-RSR leg built from it."""

from __future__ import annotations

import pytest

from hopopt import params as params_module
from hopopt.models.leg3rsr import Leg3RSR


@pytest.fixture(scope="session")
def params():
    """The packaged default `Params` (`configs/pro_omega2.toml`)."""
    return params_module.load()


@pytest.fixture(scope="session")
def leg(params):
    """`Leg3RSR` of the default parameters."""
    return Leg3RSR(params)
