"""The simulated rig: stage, dot target and two fixed cameras composed into one object.

:class:`StereoRig` is the simulator facade the environments are built on (as panda-gym
composes a robot, a task and a simulator). It answers the geometric questions exactly, without
noise: where the dot centres project (:meth:`StereoRig.features`), how they move with the
joints (:meth:`StereoRig.jacobian`, the true image Jacobian), and whether they are visible.
Measurement (detection error, added noise, rendering) lives in :mod:`vs_gym.imaging`.

Feature layout, used everywhere in the project: ``m = 4 * n_points`` values, camera 1 then
camera 2, and within a camera ``(u, v)`` per dot in the target's order (px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vs_gym.cameras import PinholeCamera, default_cameras, fundamental_matrix
from vs_gym.stage import DEG, Stage
from vs_gym.target import DotTarget

#: Number of cameras of the rig.
N_CAMERAS = 2


@dataclass(eq=False)
class StereoRig:
    """The paper's rig: a 3-DOF stage carrying a dot plate, watched by two fixed cameras.

    Parameters
    ----------
    stage : Stage
        Joint system (kinematics, ranges, step limit).
    target : DotTarget
        Dot plate; ``target.n_points`` dots are the features.
    cameras : tuple of PinholeCamera
        Camera 1 and camera 2 (default :func:`vs_gym.cameras.default_cameras`).
    image_margin : float
        A dot counts as visible when its centre is at least this far inside the image (px),
        so that the whole dot can be detected. Default 10 (the default dots' image radius is
        about 9 px).

    Examples
    --------
    >>> rig = StereoRig(target=DotTarget(n_points=2))
    >>> rig.features([0.0, 0.0, 0.0]).shape
    (8,)
    >>> rig.jacobian([0.0, 0.0, 0.0]).shape
    (8, 3)
    """

    stage: Stage = field(default_factory=Stage)
    target: DotTarget = field(default_factory=DotTarget)
    cameras: tuple[PinholeCamera, PinholeCamera] = field(default_factory=default_cameras)
    image_margin: float = 10.0

    def __post_init__(self):
        if len(self.cameras) != N_CAMERAS:
            raise ValueError(f"cameras must hold exactly {N_CAMERAS} cameras, got {len(self.cameras)}")
        # Both cameras' projection matrices stacked, so one product serves the pair.
        projections = np.vstack([camera.projection_matrix for camera in self.cameras])
        self._projection_rotation = projections[:, :3]
        self._projection_offset = projections[:, 3:4]
        self._homogeneous_basis = self._build_homogeneous_basis(projections)
        n = self.target.n_points
        sizes = [(camera.width, camera.height) for camera in self.cameras]
        #: Bounds of every feature coordinate: the images' extents (px).
        self.image_lower = np.zeros(self.n_features)
        self.image_upper = np.array([[[w - 1.0, h - 1.0]] * n for (w, h) in sizes]).ravel()
        self._feature_lower = self.image_lower + self.image_margin
        self._feature_upper = self.image_upper - self.image_margin

    @property
    def n_points(self) -> int:
        """Number of dots used as features (2 to 5)."""
        return self.target.n_points

    @property
    def n_features(self) -> int:
        """Length ``m`` of the feature vector: 2 coordinates x 2 cameras x n_points."""
        return 2 * N_CAMERAS * self.target.n_points

    @property
    def fundamental_matrix(self) -> np.ndarray:
        """The true fundamental matrix, ``[x2; 1]^T F [x1; 1] = 0`` (ground truth, for tests)."""
        return fundamental_matrix(*self.cameras)

    def _build_homogeneous_basis(self, projections: np.ndarray) -> np.ndarray:
        """Matrix ``G`` with ``G @ z(q)`` = every dot's homogeneous pixel, numerators then depths.

        A dot at ``(x, y)`` on the plate is at ``X = (cr x - sr y + q0, ct (sr x + cr y) - st L,
        st (sr x + cr y) + ct L)`` (c/s: cosine/sine of tilt t and roll r, L the arm), which is
        linear in ``z = (cr, sr, q0, ct sr, ct cr, st, st sr, st cr, ct, 1)``. So its homogeneous
        projection ``P [X; 1]`` is ``G z`` for a constant ``G``, and a simulation step costs one
        small matrix-vector product instead of a chain of rotations and projections.
        """
        x, y = self.target.local_points()[:, 0], self.target.local_points()[:, 1]
        arm = self.stage.arm_length
        rows_numerator, rows_depth = [], []
        for camera in range(N_CAMERAS):
            rows = projections[3 * camera : 3 * camera + 3]
            for dot in range(self.target.n_points):
                coefficients = [
                    np.array(
                        [
                            r[0] * x[dot],
                            -r[0] * y[dot],
                            r[0],
                            r[1] * x[dot],
                            r[1] * y[dot],
                            -r[1] * arm,
                            r[2] * x[dot],
                            r[2] * y[dot],
                            r[2] * arm,
                            r[3],
                        ]
                    )
                    for r in rows
                ]
                rows_numerator += coefficients[:2]
                rows_depth += [coefficients[2]] * 2
        return np.vstack(rows_numerator + rows_depth)

    def features(self, q) -> np.ndarray:
        """Noise-free projections of the dot centres at joint positions ``q``.

        Parameters
        ----------
        q : array_like, shape (3,)
            Joint positions ``(mm, deg, deg)``.

        Returns
        -------
        ndarray, shape (m,)
            Pixel coordinates in the project's feature layout (px).
        """
        tilt, roll = float(q[1]) * DEG, float(q[2]) * DEG
        ct, st, cr, sr = math.cos(tilt), math.sin(tilt), math.cos(roll), math.sin(roll)
        homogeneous = self._homogeneous_basis @ np.array(
            [cr, sr, float(q[0]), ct * sr, ct * cr, st, st * sr, st * cr, ct, 1.0]
        )
        m = self.n_features
        return homogeneous[:m] / homogeneous[m:]

    def dot_pixels(self, q) -> np.ndarray:
        """Noise-free dot centres per camera, shape ``(2, n_points, 2)`` (px)."""
        return self.features(q).reshape(N_CAMERAS, self.n_points, 2)

    def jacobian(self, q) -> np.ndarray:
        """The true image Jacobian ``ds/dq`` of the noise-free features (analytic).

        Parameters
        ----------
        q : array_like, shape (3,)
            Joint positions ``(mm, deg, deg)``.

        Returns
        -------
        ndarray, shape (m, 3)
            Columns in px/mm, px/deg, px/deg.
        """
        rotation, position, d_rotation, d_position = self.stage.plate_pose_and_derivatives(q)
        local = self.target.local_points()
        world = local @ rotation.T + position  # (N, 3)
        d_world = local @ d_rotation.transpose(0, 2, 1) + d_position[:, None, :]  # (3, N, 3)
        homogeneous = (world @ self._projection_rotation.T + self._projection_offset.T).reshape(-1, N_CAMERAS, 3)
        d_homogeneous = (d_world @ self._projection_rotation.T).reshape(3, -1, N_CAMERAS, 3)
        depth, d_depth = homogeneous[..., 2:], d_homogeneous[..., 2:]
        d_pixels = (d_homogeneous[..., :2] * depth - homogeneous[..., :2] * d_depth) / depth**2  # (3, N, 2, 2)
        return d_pixels.transpose(2, 1, 3, 0).reshape(self.n_features, 3)

    def features_visible(self, features) -> bool:
        """Whether every dot of a feature vector lies inside both images (by ``image_margin``)."""
        return bool(np.all(features >= self._feature_lower) and np.all(features <= self._feature_upper))

    def visible(self, q) -> bool:
        """Whether every dot is inside both images at joint positions ``q``."""
        return self.features_visible(self.features(q))
