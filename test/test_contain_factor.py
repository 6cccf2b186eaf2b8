"""
The closed-form largest generalised eigenvalue of 2 x 2 pairs (windows/pieces.py).

Cross-checked against numpy's eigenvalues (the computation of ``_contain_factor`` in
core/offline/pipeline.py) on seeded random pairs, and against a brute force over
directions (the Rayleigh quotient ``n' W n / n' B n``) on small cases, with adversarial
pairs: equal shapes, rotated copies, nearly singular and very eccentric ellipses.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import world_shape
from skidsync_ros.core.offline.pipeline import _contain_factor
from skidsync_ros.core.offline.windows.pieces import (contain_factor,
                                                      largest_generalized_eigenvalue)


def _numpy_value(shape: np.ndarray, base: np.ndarray) -> float:
    values, vectors = np.linalg.eigh(base)
    root_inv = vectors @ np.diag(1.0 / np.sqrt(values)) @ vectors.T
    return float(np.linalg.eigvalsh(root_inv @ shape @ root_inv).max())


def _brute_value(shape: np.ndarray, base: np.ndarray, count: int = 20_001) -> float:
    """Max of the Rayleigh quotient over sampled directions, refined around the best."""
    low, high, best = 0.0, math.pi, -math.inf
    for _ in range(6):      # each round zooms in on the best direction found so far
        angles = np.linspace(low, high, count)
        normals = np.column_stack([np.cos(angles), np.sin(angles)])
        top = np.einsum('ki,ij,kj->k', normals, shape, normals)
        bottom = np.einsum('ki,ij,kj->k', normals, base, normals)
        ratios = top / bottom
        k = int(np.argmax(ratios))
        best = max(best, float(ratios[k]))
        step = angles[1] - angles[0]
        low, high = angles[k] - 2.0 * step, angles[k] + 2.0 * step
    return best


def _random_psd(rng: np.random.Generator) -> np.ndarray:
    factor = rng.normal(0.0, 0.3, (2, 2))
    return factor @ factor.T


def test_against_numpy_on_random_pairs() -> None:
    rng = np.random.default_rng(2026)
    for _ in range(2000):
        shape, base = _random_psd(rng), _random_psd(rng) + 1e-3 * np.eye(2)
        assert largest_generalized_eigenvalue(shape, base) == pytest.approx(
            _numpy_value(shape, base), rel=1e-9, abs=1e-12)


def test_contain_factor_equals_the_pipeline_one_up_to_rounding() -> None:
    rng = np.random.default_rng(2027)
    base = np.diag([0.02, 0.03])
    for _ in range(300):
        level = float(rng.uniform(1.0, 3.0))
        others = [world_shape(level * base, float(a)) for a in rng.uniform(-3.2, 3.2, 4)]
        cover = world_shape(level * base, float(rng.uniform(-3.2, 3.2)))
        assert contain_factor(cover, others) == pytest.approx(_contain_factor(cover, others),
                                                              rel=1e-12)
    assert contain_factor(base, [0.5 * base]) == 1.0


@pytest.mark.parametrize('shape, base', [
    (np.diag([0.02, 0.03]), np.diag([0.02, 0.03])),                     # equal: 1
    (world_shape(np.diag([0.01, 0.04]), 0.7), np.diag([0.01, 0.04])),   # rotated copy
    (np.diag([1e-12, 0.04]), np.diag([0.04, 1e-8])),                    # near singular
    (world_shape(np.diag([1e-6, 1.0]), 1e-4), np.diag([1e-6, 1.0])),    # eccentric, tiny turn
    (np.zeros((2, 2)), np.eye(2)),                                      # a point
    (np.array([[0.0, 0.1], [0.1, 0.0]]), np.eye(2)),                    # indefinite
    (-np.eye(2), np.diag([1.0, 2.0])),                                  # negative definite
])
def test_adversarial_pairs_against_brute_force(shape: np.ndarray, base: np.ndarray) -> None:
    value = largest_generalized_eigenvalue(shape, base)
    brute = _brute_value(shape, base)
    assert brute <= value + 1e-12 * max(1.0, abs(value))
    assert value == pytest.approx(brute, rel=1e-9, abs=1e-12)
    assert value == pytest.approx(_numpy_value(shape, base), rel=1e-7, abs=1e-12)
    # Loewner: s B - W is positive semidefinite at s = value, not below it.
    margin = np.linalg.eigvalsh(value * base - shape).min()
    assert margin >= -1e-9 * max(1.0, abs(value)) * np.abs(base).max()


def test_refuses_a_base_that_is_not_positive_definite() -> None:
    for base in (np.zeros((2, 2)), np.diag([1.0, -1.0]), np.diag([math.nan, 1.0])):
        with pytest.raises(InputError):
            largest_generalized_eigenvalue(np.eye(2), base)
