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

from dataclasses import dataclass, field

import numpy as np

from vs_gym.cameras import PinholeCamera, default_cameras, fundamental_matrix
from vs_gym.stage import Stage
from vs_gym.target import DotTarget
from vs_gym.validation import check_number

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
        if not isinstance(self.stage, Stage):
            raise ValueError(f"stage must be a vs_gym.stage.Stage, got {self.stage!r}")
        if not isinstance(self.target, DotTarget):
            raise ValueError(f"target must be a vs_gym.target.DotTarget, got {self.target!r}")
        cameras = self.cameras
        if (
            not isinstance(cameras, (tuple, list))
            or len(cameras) != N_CAMERAS
            or not all(isinstance(camera, PinholeCamera) for camera in cameras)
        ):
            raise ValueError(
                f"cameras must be {N_CAMERAS} vs_gym.cameras.PinholeCamera (camera 1, camera 2), got {cameras!r}"
            )
        self.cameras = tuple(cameras)
        self.image_margin = check_number("image_margin", self.image_margin, low=0, unit="px")
        # Both cameras' projection matrices stacked, so one product serves the pair.
        projections = np.vstack([camera.projection_matrix for camera in self.cameras])
        # Stored transposed and contiguous: a product with a transposed view can fall off
        # OpenBLAS's fast path (milliseconds instead of microseconds on a busy machine).
        self._homogeneous_basis_t = np.ascontiguousarray(
            self.homogeneous_basis(self.target.local_points()[:, :2], projections).T
        )
        # The same with every column twice (numerators twice, then depths twice): features_twice_at.
        m = self.n_features
        numerators, depths = self._homogeneous_basis_t[:, :m], self._homogeneous_basis_t[:, m:]
        self._homogeneous_basis_twice_t = np.ascontiguousarray(np.hstack([numerators, numerators, depths, depths]))
        n = self.target.n_points
        sizes = [(camera.width, camera.height) for camera in self.cameras]
        #: Bounds of every feature coordinate: the images' extents (px).
        self.image_lower = np.zeros(self.n_features)
        self.image_upper = np.array([[[w - 1.0, h - 1.0]] * n for (w, h) in sizes]).ravel()
        self._feature_lower = self.image_lower + self.image_margin
        self._feature_upper = self.image_upper - self.image_margin
        self._feature_centre = 0.5 * (self._feature_lower + self._feature_upper)
        self._feature_half_width = 0.5 * (self._feature_upper - self._feature_lower)
        self._shared_bounds = None
        self._workspace_margin = None
        if len(set(sizes)) == 1:
            lower, upper = self._feature_lower.tolist(), self._feature_upper.tolist()
            self._shared_bounds = (lower[0], upper[0], lower[1], upper[1])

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

    def homogeneous_basis(self, plate_points, projections: np.ndarray | None = None) -> np.ndarray:
        """Matrix ``G`` with ``G @ z(q)`` = the homogeneous pixels of plate points, numerators then depths.

        A plate point ``(x, y)`` is at ``(x B[0] + y B[1] + B[3]) @ z(q)`` in homogeneous world
        coordinates (the stage's :attr:`~vs_gym.stage.Stage.plate_basis` and joint terms
        :meth:`~vs_gym.stage.Stage.joint_terms`), so its homogeneous projection ``P [X; 1]``
        is ``G z`` for a constant ``G``, and a simulation step costs one small
        matrix-vector product instead of a chain of rotations and projections.

        Parameters
        ----------
        plate_points : array_like, shape (N, 2)
            Points in the plate frame (mm).
        projections : ndarray, shape (6, 4), optional
            Both cameras' projection matrices stacked (default: the rig's).

        Returns
        -------
        ndarray, shape (2 * 2 * N * 2, n_terms)
            The first ``4 N`` rows give the pixel numerators in the feature layout (camera 1
            then camera 2, (u, v) per point), the last ``4 N`` the matching depths.
        """
        if projections is None:
            projections = np.vstack([camera.projection_matrix for camera in self.cameras])
        plate_points = np.asarray(plate_points, dtype=float).reshape(-1, 2)
        basis = self.stage.plate_basis
        # Homogeneous world coefficients of every point, (N, 4, n_terms).
        world = plate_points[:, 0, None, None] * basis[0] + plate_points[:, 1, None, None] * basis[1] + basis[3]
        pixels = np.einsum("cr,nrt->cnt", projections.reshape(N_CAMERAS * 3, 4), world).reshape(
            N_CAMERAS, 3, len(plate_points), -1
        )
        numerators = pixels[:, :2].transpose(0, 2, 1, 3).reshape(-1, pixels.shape[-1])
        depths = np.repeat(pixels[:, 2], 2, axis=1).reshape(-1, pixels.shape[-1])
        return np.vstack([numerators, depths])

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
        return self.features_at(float(q[0]), float(q[1]), float(q[2]))

    def features_at(self, carriage: float, tilt: float, roll: float) -> np.ndarray:
        """:meth:`features` for joint positions given as three floats (mm, deg, deg); the fast path of a step."""
        homogeneous = self.stage.joint_terms_at(carriage, tilt, roll).dot(self._homogeneous_basis_t)
        m = self.n_features
        return homogeneous[:m] / homogeneous[m:]

    def features_twice_at(self, carriage: float, tilt: float, roll: float) -> np.ndarray:
        """:meth:`features_at` twice in one vector, shape ``(2 m,)`` (px).

        A step adds two noise rows at once to it (detection error, and detection error plus
        added noise): one sum instead of two on the hot path.
        """
        homogeneous = self.stage.joint_terms_at(carriage, tilt, roll).dot(self._homogeneous_basis_twice_t)
        half = len(homogeneous) // 2
        return np.divide(homogeneous[:half], homogeneous[half:])

    def features_at_each(self, joint_positions, out: np.ndarray | None = None) -> np.ndarray:
        """:meth:`features_at` of each row of ``joint_positions`` (K, 3), bit for bit, shape ``(K, m)`` (px).

        The vector env's step relies on the bits (a test checks them): the joint terms come
        from the same formula (:meth:`~vs_gym.stage.Stage._terms`; numpy's array
        ``cos``/``sin`` give ``math``'s values on the platforms tested), and the product is
        one matrix-vector product per row (``numpy.vecmat``, the kernel of a 1-D ``dot``), not
        a matrix product, whose summation order differs (:meth:`features_many` is that
        faster product, whose last bits differ). ``out`` (K, m), optional, receives the result.
        """
        homogeneous = np.vecmat(self.stage.joint_terms(joint_positions), self._homogeneous_basis_t)
        m = self.n_features
        return np.divide(homogeneous[:, :m], homogeneous[:, m:], out=out)

    def features_many(self, joint_positions) -> np.ndarray:
        """Noise-free features at every row of ``joint_positions`` (K, 3), shape ``(K, m)`` (px)."""
        homogeneous = self.stage.joint_terms(joint_positions) @ self._homogeneous_basis_t
        m = self.n_features
        return homogeneous[:, :m] / homogeneous[:, m:]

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
        return self.jacobian_many(np.asarray(q, dtype=float).reshape(1, 3))[0]

    def jacobian_many(self, joint_positions) -> np.ndarray:
        """:meth:`jacobian` at each row of ``joint_positions`` (K, 3), shape ``(K, m, 3)``.

        The quotient rule on ``G z(q)`` (:meth:`homogeneous_basis`) with the stage's
        ``dz/dq`` (:meth:`~vs_gym.stage.Stage.joint_terms_derivative`): the same kinematics
        as the features, whatever the stage. Row ``k`` is bit-identical to ``jacobian(joint_positions[k])``
        whatever ``K`` (a test checks it), so that a batch of poses gives the Jacobians of single
        calls: the projective terms are one vector-matrix product per row (``numpy.vecmat``; a
        matrix product of ``K`` rows sums in another order), as in :meth:`features_at_each`.
        """
        joint_positions = np.asarray(joint_positions, dtype=float).reshape(-1, 3)
        m = self.n_features
        homogeneous = np.vecmat(self.stage.joint_terms(joint_positions), self._homogeneous_basis_t)  # (K, 2m)
        d_homogeneous = self.stage.joint_terms_derivative(joint_positions) @ self._homogeneous_basis_t  # (K, 3, 2m)
        numerators, depths = homogeneous[:, None, :m], homogeneous[:, None, m:]
        d_numerators, d_depths = d_homogeneous[..., :m], d_homogeneous[..., m:]
        jacobian = (d_numerators * depths - numerators * d_depths) / depths**2  # (K, 3, m)
        return jacobian.transpose(0, 2, 1)

    def features_visible(self, features) -> bool:
        """Whether every dot of a feature vector lies inside both images (by ``image_margin``)."""
        if self._shared_bounds is not None:
            # Both images the same size: four min/max over plain floats, the cheapest test.
            u_low, u_high, v_low, v_high = self._shared_bounds
            values = features.tolist()
            u, v = values[0::2], values[1::2]
            return min(u) >= u_low and max(u) <= u_high and min(v) >= v_low and max(v) <= v_high
        return bool(np.maximum.reduce(np.abs(features - self._feature_centre) - self._feature_half_width) <= 0.0)

    def features_visible_many(self, features) -> np.ndarray:
        """:meth:`features_visible` for each row of ``features`` (K, m), shape (K,) bool."""
        return np.all(np.abs(np.asarray(features) - self._feature_centre) <= self._feature_half_width, axis=1)

    def visible(self, q) -> bool:
        """Whether every dot is inside both images at joint positions ``q``."""
        return self.features_visible(self.features(q))

    def poses_visible(self, joint_positions) -> np.ndarray:
        """:meth:`visible` for each row of ``joint_positions`` (K, 3), shape (K,) bool.

        Poses inside the joint ranges are visible without projecting them when the
        :meth:`workspace_margin` is positive.
        """
        joint_positions = np.asarray(joint_positions, dtype=float).reshape(-1, 3)
        in_ranges = np.all(
            (joint_positions >= self.stage.lower_array) & (joint_positions <= self.stage.upper_array), axis=1
        )
        if self.workspace_margin() > 0 and in_ranges.all():
            return in_ranges
        return self.features_visible_many(self.features_many(joint_positions))

    def workspace_margin(self, samples_per_joint: int = 9) -> float:
        """How far inside the visibility bounds every noise-free dot stays over the whole joint box (px).

        A lower bound: the smallest distance to the bounds (``image_margin`` inside each image)
        over a grid of ``samples_per_joint``^3 poses spanning the joint ranges, minus twice the
        largest change of a feature within a grid cell predicted by the Jacobian at the grid
        (finite differences). Any measurement whose noise stays below it in every coordinate
        is visible, which spares a step the visibility test. Zero or negative when part of the
        workspace is out of view. Computed once per rig.
        """
        if self._workspace_margin is not None and self._workspace_margin[0] == samples_per_joint:
            return self._workspace_margin[1]
        stage = self.stage
        axes = [np.linspace(low, high, samples_per_joint) for low, high in zip(stage.lower, stage.upper, strict=True)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        features = self.features_many(grid)
        inside = np.minimum(features - self._feature_lower, self._feature_upper - features).min()
        cell = (stage.upper_array - stage.lower_array) / (samples_per_joint - 1)
        delta = 1e-3
        change = np.zeros_like(features)
        for joint in range(3):
            step = np.zeros(3)
            step[joint] = delta
            slope = (self.features_many(grid + step) - self.features_many(grid - step)) / (2 * delta)
            change += np.abs(slope) * cell[joint] / 2
        margin = float(inside - 2.0 * change.max())
        self._workspace_margin = (samples_per_joint, margin)
        return margin
