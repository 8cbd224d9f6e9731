"""shared.geometry: the one homography transfer and its shape contract."""

from __future__ import annotations

import numpy as np
import pytest

from vservo.shared.geometry.homography import transfer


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


def test_thetau_rotations_are_opencvs_rodrigues_and_invert() -> None:
    import cv2

    from vservo.shared.geometry.frames import pose_vector, rotation_thetau, thetau_rotation

    rng = np.random.default_rng(9)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate(
        [rng.uniform(0, np.pi, 34), [0.0, 1e-10, 1e-4, np.pi - 1e-7, np.pi - 1e-3, 3.0]]
    )
    for k, a in zip(axes, angles, strict=True):
        r = k * a
        R = thetau_rotation(r)
        reference, _ = cv2.Rodrigues(r)
        np.testing.assert_allclose(R, reference, atol=1e-12)
        back = rotation_thetau(R)
        # Rotations by π about k and −k are one rotation.
        same = np.allclose(back, r, atol=1e-6) or (
            a > np.pi - 1e-3 and np.allclose(back, -r, atol=1e-6)
        )
        assert same, (r, back)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = thetau_rotation([0.1, -0.2, 0.3]), [1.0, 2.0, 3.0]
    np.testing.assert_allclose(pose_vector(T), [1, 2, 3, 0.1, -0.2, 0.3], atol=1e-12)
