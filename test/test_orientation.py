"""Tests of the planar orientation formulas (core/common/orientation.py), without ROS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from skidsync_ros.core.common.orientation import quaternion_of_yaw, yaw_of_quaternion

pytestmark = pytest.mark.pure


@pytest.mark.parametrize('yaw', np.linspace(-math.pi + 1e-9, math.pi - 1e-9, 37))
def test_round_trip(yaw: float) -> None:
    """Yaw to quaternion to yaw is the identity on (-pi, pi), and the quaternion is unit."""
    quaternion = quaternion_of_yaw(yaw)
    assert math.isclose(sum(c * c for c in quaternion), 1.0, rel_tol=1e-12)
    assert yaw_of_quaternion(*quaternion) == pytest.approx(yaw, abs=1e-12)


def test_yaw_matches_the_rotation_matrix_of_any_quaternion() -> None:
    """For any quaternion (not only planar ones) the yaw is atan2(R10, R00) of its matrix."""
    rng = np.random.default_rng(7)
    for x, y, z, w in rng.normal(size=(200, 4)):
        norm = x * x + y * y + z * z + w * w
        r00 = (w * w + x * x - y * y - z * z) / norm
        r10 = 2.0 * (x * y + w * z) / norm
        assert yaw_of_quaternion(x, y, z, w) == pytest.approx(math.atan2(r10, r00), abs=1e-12)


def test_scale_invariant_and_unchecked() -> None:
    """A scaled quaternion has the same yaw; the zero quaternion gives 0, nan gives nan."""
    x, y, z, w = quaternion_of_yaw(1.2)
    assert yaw_of_quaternion(3 * x, 3 * y, 3 * z, 3 * w) == pytest.approx(1.2, abs=1e-12)
    assert yaw_of_quaternion(0.0, 0.0, 0.0, 0.0) == 0.0
    assert math.isnan(yaw_of_quaternion(math.nan, 0.0, 0.0, 1.0))
