"""Pose arithmetic against plain references (Rodrigues' formula, matrix products)."""

from __future__ import annotations

import numpy as np
import pytest

import canopy
from canopy.records import matrix_from_quaternion, quaternion_from_matrix


def rodrigues(axis, angle) -> np.ndarray:
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_quaternions_and_matrices_agree_with_rodrigues():
    rng = np.random.default_rng(11)
    # Random axes and angles, and the near-180° turns where w is smallest.
    angles = np.concatenate([rng.uniform(-np.pi, np.pi, 200), np.pi - rng.uniform(0, 1e-3, 20)])
    for angle in angles:
        axis = rng.normal(size=3)
        r = rodrigues(axis, angle)
        k = axis / np.linalg.norm(axis)
        q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * k])
        q = -q if q[0] < 0 else q
        np.testing.assert_allclose(matrix_from_quaternion(q), r, atol=1e-12)
        back = quaternion_from_matrix(r)
        assert back[0] >= 0 and abs(np.linalg.norm(back) - 1) < 1e-12
        # q and -q are one rotation; at w = 0 either sign is right.
        assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9


def test_pose_matrices_compose_and_transform_points():
    rng = np.random.default_rng(5)
    a = canopy.Pose.from_matrix(np.hstack([rodrigues([0, 0, 1], 0.7), [[1.0], [2.0], [3.0]]]))
    b = canopy.Pose.from_matrix(
        np.vstack([np.hstack([rodrigues([1, 1, 0], -2.0), [[-4.0], [0.5], [0.0]]]), [0, 0, 0, 1]])
    )
    np.testing.assert_allclose((a @ b).matrix(), a.matrix() @ b.matrix(), atol=1e-12)
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(
        a.transform(p), p @ a.matrix()[:3, :3].T + a.matrix()[:3, 3], atol=1e-12
    )
    with pytest.raises(canopy.ArgumentError, match="matrix"):
        canopy.Pose.from_matrix(np.eye(3))
    with pytest.raises(canopy.ArgumentError, match="rotation_wxyz"):
        canopy.Pose((0, 0, 0), (1, 0, 0))


def test_error_classes_map_every_status_code():
    import grpc

    from canopy.errors import BY_CODE

    assert set(BY_CODE) == set(grpc.StatusCode) - {grpc.StatusCode.OK}
    for code, cls in BY_CODE.items():
        assert issubclass(cls, canopy.RpcError) and cls.code is code
        assert cls.__name__.lower() == code.name.replace("_", "").lower()
