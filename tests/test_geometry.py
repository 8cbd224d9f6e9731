"""shared.geometry: the one homography transfer and its shape contract."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry.homography import transfer


def test_transfer_maps_points_through_the_homography() -> None:
    rng = np.random.default_rng(3)
    H = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
    xy = rng.uniform(0, 640, (20, 2))
    p = np.column_stack([xy, np.ones(20)]) @ H.T
    np.testing.assert_array_equal(transfer(H, xy), p[:, :2] / p[:, 2:3])
    assert transfer(H, np.zeros((0, 2))).shape == (0, 2)


def test_points_sent_to_infinity_come_back_as_nan() -> None:
    H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # w = x
    out = transfer(H, np.array([[0.0, 5.0], [2.0, 3.0]]))
    assert np.isnan(out[0]).all() and np.allclose(out[1], [1.0, 1.5])


@pytest.mark.parametrize(
    ("H", "xy"),
    [(np.eye(2), np.zeros((3, 2))), (np.eye(3), np.zeros((3, 3))), (np.eye(3), np.zeros(4))],
)
def test_other_shapes_are_refused(H: np.ndarray, xy: np.ndarray) -> None:
    with pytest.raises(ValueError, match="must be"):
        transfer(H, xy)
