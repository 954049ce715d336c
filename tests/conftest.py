"""Shared fixtures: seeded randomness in one place, the default robot and its kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from planner.model.kinematics import kinematics_for
from planner.model.robot import load_robot

SEED = 20261213


def rng(offset: int = 0) -> np.random.Generator:
    """The one seeded generator of the test suite (offset to decorrelate tests)."""
    return np.random.default_rng(SEED + offset)


@pytest.fixture(scope="session")
def robot():
    return load_robot()


@pytest.fixture(scope="session")
def kin(robot):
    return kinematics_for(robot)
