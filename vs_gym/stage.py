"""The joint system: one prismatic and two revolute joints carrying the dot plate.

The paper's rig is a Newport MM3000 positioner with "a prismatic and two revolute joints"; it
does not give the kinematic layout. This module takes the simplest layout in which every joint
moves the dots in a distinct way as seen from the cameras, so that the 20 x 3 image Jacobian is
well conditioned over the whole workspace:

1. ``q[0]`` (mm): a linear carriage translating along the world x axis (image horizontal);
2. ``q[1]`` (deg): a tilt stage rotating about the world x axis, at the carriage; the plate
   sits at the end of an arm of length ``arm_length`` (mm) along +z, so tilting swings the
   plate up and down (image vertical);
3. ``q[2]`` (deg): a roll stage at the end of the arm, rotating the plate in its own plane
   about the arm's axis (the dots turn about the plate centre).

World frame (mm): origin on the tilt axis at ``q = 0``; x to the right, y up, z towards the
cameras. With all joints at zero the plate lies in the plane z = ``arm_length``, facing +z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vs_gym.validation import check_number

#: Degrees to radians, used by every revolute joint (joint positions are in degrees).
DEG = math.pi / 180.0
#: Up to this many poses, :meth:`Stage.joint_terms` computes pose by pose from floats (cheaper than numpy's calls).
FEW_POSES = 8


@dataclass(frozen=True)
class Stage:
    """Kinematics, ranges and speed limit of the 3-DOF joint system.

    Parameters
    ----------
    arm_length : float
        Distance from the tilt axis to the plate (mm). Default 80.
    lower, upper : tuple of float
        Joint ranges ``(mm, deg, deg)``. Default ``(-60, -20, -30)`` to ``(60, 20, 30)``.
    max_step : tuple of float
        The largest joint move in one control period ``(mm, deg, deg)``. The paper limited the
        positioner's motion to what it can do while one image pair is acquired and processed;
        the default ``(6, 3, 4)`` is well above the reference motion of the default
        trajectories (about 1.5 mm or deg per period), so that a controller with the true
        Jacobian reaches its limit only at the links between trajectories.

    Examples
    --------
    >>> stage = Stage()
    >>> stage.plate_pose([0.0, 0.0, 0.0])[1]
    array([ 0.,  0., 80.])
    >>> stage.joint_terms([[0.0, 0.0, 0.0]]).shape
    (1, 10)
    """

    arm_length: float = 80.0
    lower: tuple[float, float, float] = (-60.0, -20.0, -30.0)
    upper: tuple[float, float, float] = (60.0, 20.0, 30.0)
    max_step: tuple[float, float, float] = (6.0, 3.0, 4.0)
    joint_names: tuple[str, str, str] = field(default=("carriage", "tilt", "roll"), repr=False)
    joint_units: tuple[str, str, str] = field(default=("mm", "deg", "deg"), repr=False)

    def __post_init__(self):
        for name in ("lower", "upper", "max_step"):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or np.ndim(value) != 1 or len(value) != 3:
                raise ValueError(f"{name} must have 3 entries (mm, deg, deg), got {value!r}")
            low = 0 if name == "max_step" else None
            entries = tuple(
                check_number(f"{name}[{joint}]", entry, low=low, low_open=True, unit=unit)
                for joint, (entry, unit) in enumerate(zip(value, ("mm", "deg", "deg"), strict=True))
            )
            object.__setattr__(self, name, entries)
        if not all(low < high for low, high in zip(self.lower, self.upper, strict=True)):
            raise ValueError(f"lower must be below upper for every joint, got {self.lower} and {self.upper}")
        object.__setattr__(
            self, "arm_length", check_number("arm_length", self.arm_length, low=0, low_open=True, unit="mm")
        )

    @property
    def n_joints(self) -> int:
        """Number of joints (3)."""
        return 3

    @property
    def lower_array(self) -> np.ndarray:
        """Lower joint limits as an array ``(mm, deg, deg)``."""
        return np.asarray(self.lower, dtype=float)

    @property
    def upper_array(self) -> np.ndarray:
        """Upper joint limits as an array ``(mm, deg, deg)``."""
        return np.asarray(self.upper, dtype=float)

    @property
    def max_step_array(self) -> np.ndarray:
        """Per-period joint step limit as an array ``(mm, deg, deg)``."""
        return np.asarray(self.max_step, dtype=float)

    # --- kinematics: the one description of how the joints move the plate ------------------
    #: Number of joint terms ``z(q)`` (:meth:`joint_terms`).
    n_terms = 10

    @staticmethod
    def _terms(carriage, tilt, roll, cos, sin, one):
        """The joint terms ``z(q)`` from joint values (floats or arrays) and the ``cos``/``sin`` to use.

        Written once for both forms of :meth:`joint_terms_at` (floats, ``math``) and
        :meth:`joint_terms` (arrays, numpy), which therefore compute the same values.
        """
        tilt, roll = tilt * DEG, roll * DEG
        ct, st, cr, sr = cos(tilt), sin(tilt), cos(roll), sin(roll)
        return (cr, sr, carriage, ct * sr, ct * cr, st, st * sr, st * cr, ct, one)

    def joint_terms(self, joint_positions) -> np.ndarray:
        """The joint terms ``z(q)`` at each row of ``joint_positions`` (K, 3), shape ``(K, n_terms)``.

        The stage's kinematics in linear form: every plate quantity is linear in ``z(q)``
        (:attr:`plate_basis`). For this stage a plate point ``(x, y)`` is at
        ``(cr x - sr y + q0, ct (sr x + cr y) - st L, st (sr x + cr y) + ct L)`` (c/s: cosine/sine
        of tilt t and roll r, L the arm), linear in
        ``z = (cr, sr, q0, ct sr, ct cr, st, st sr, st cr, ct, 1)``.

        A stage with other kinematics subclasses :class:`Stage` and overrides :meth:`_terms`,
        :meth:`joint_terms_derivative` and :attr:`plate_basis` (and :attr:`n_terms`): the
        features, the Jacobian, the rendering and the calibration all follow from them.

        Up to :data:`FEW_POSES` rows are computed pose by pose from floats, as
        :meth:`joint_terms_at` (``math``'s ``cos``/``sin``): numpy's calls on short arrays cost
        more than the floats' arithmetic. The two give the same bits (numpy's array
        ``cos``/``sin`` are ``math``'s on the platforms tested; a test checks both paths).
        """
        q = np.asarray(joint_positions, dtype=float).reshape(-1, 3)
        if len(q) <= FEW_POSES:
            terms_of = self._terms
            return np.array(
                [terms_of(carriage, tilt, roll, math.cos, math.sin, 1.0) for carriage, tilt, roll in q.tolist()],
                dtype=float,
            ).reshape(len(q), self.n_terms)
        terms = np.empty((len(q), self.n_terms))
        for index, term in enumerate(self._terms(q[:, 0], q[:, 1], q[:, 2], np.cos, np.sin, 1.0)):
            terms[:, index] = term
        return terms

    def joint_terms_at(self, carriage: float, tilt: float, roll: float) -> np.ndarray:
        """:meth:`joint_terms` of one pose as three floats (mm, deg, deg), shape ``(n_terms,)``: a step's path."""
        return np.array(self._terms(carriage, tilt, roll, math.cos, math.sin, 1.0), dtype=float)

    def joint_terms_derivative(self, joint_positions) -> np.ndarray:
        """``dz/dq`` at each row of ``joint_positions`` (K, 3), shape ``(K, 3, n_terms)`` (per mm, per deg)."""
        q = np.asarray(joint_positions, dtype=float).reshape(-1, 3)
        tilt, roll = q[:, 1] * DEG, q[:, 2] * DEG
        ct, st, cr, sr = np.cos(tilt), np.sin(tilt), np.cos(roll), np.sin(roll)
        derivative = np.zeros((len(q), 3, self.n_terms))
        derivative[:, 0, 2] = 1.0
        # d/d tilt (per degree): ct -> -st, st -> ct.
        derivative[:, 1, 3], derivative[:, 1, 4], derivative[:, 1, 5] = -st * sr, -st * cr, ct
        derivative[:, 1, 6], derivative[:, 1, 7], derivative[:, 1, 8] = ct * sr, ct * cr, -st
        # d/d roll (per degree): cr -> -sr, sr -> cr.
        derivative[:, 2, 0], derivative[:, 2, 1], derivative[:, 2, 3] = -sr, cr, ct * cr
        derivative[:, 2, 4], derivative[:, 2, 6], derivative[:, 2, 7] = -ct * sr, st * cr, -st * sr
        derivative[:, 1:] *= DEG
        return derivative

    @property
    def plate_basis(self) -> np.ndarray:
        """Coefficients of the plate frame in the joint terms, shape ``(4, 4, n_terms)``.

        ``plate_basis[a] @ z(q)`` is, in homogeneous world coordinates, the plate's x axis
        (``a = 0``), y axis (1), normal (2) and centre (3, mm): a plate point ``(x, y, w)`` is at
        ``(x B[0] + y B[1] + w B[2] + B[3]) @ z(q)``.
        """
        basis = np.zeros((4, 4, self.n_terms))
        basis[0, 0, 0], basis[0, 1, 3], basis[0, 2, 6] = 1.0, 1.0, 1.0  # x axis: (cr, ct sr, st sr)
        basis[1, 0, 1], basis[1, 1, 4], basis[1, 2, 7] = -1.0, 1.0, 1.0  # y axis: (-sr, ct cr, st cr)
        basis[2, 1, 5], basis[2, 2, 8] = -1.0, 1.0  # normal: (0, -st, ct)
        basis[3, 0, 2], basis[3, 1, 5], basis[3, 2, 8], basis[3, 3, 9] = 1.0, -self.arm_length, self.arm_length, 1.0
        return basis

    def plate_poses(self, joint_positions) -> tuple[np.ndarray, np.ndarray]:
        """Rotations ``(K, 3, 3)`` (plate axes as columns) and centres ``(K, 3)`` (mm) of the plate.

        From :meth:`joint_terms` and :attr:`plate_basis`.
        """
        frame = np.einsum("akt,nt->nka", self.plate_basis[:, :3], self.joint_terms(joint_positions))
        return frame[:, :, :3], frame[:, :, 3]

    def plate_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`plate_poses` of one pose ``q`` ``(mm, deg, deg)``: rotation (3, 3), centre (3,) (mm)."""
        rotation, position = self.plate_poses(q)
        return rotation[0], position[0]

    def plate_pose_and_derivatives(self, q):
        """Plate pose and its derivatives with respect to the joints, at one pose ``q``.

        Returns ``(rotation, position, d_rotation, d_position)`` where ``d_rotation[j]`` is
        dR/dq_j (3 x 3) and ``d_position[j]`` is dp/dq_j (3,), per mm or per degree; from
        :meth:`joint_terms_derivative` and :attr:`plate_basis`.
        """
        rotation, position = self.plate_pose(q)
        derivative = np.einsum("akt,jt->jka", self.plate_basis[:, :3], self.joint_terms_derivative(q)[0])
        return rotation, position, derivative[:, :, :3], derivative[:, :, 3]

    def clip_to_range(self, q) -> np.ndarray:
        """Joint positions clipped to the joint ranges ``(mm, deg, deg)``."""
        return np.clip(np.asarray(q, dtype=float), self.lower_array, self.upper_array)

    def sample_positions(self, rng: np.random.Generator, size: int, margin: float = 0.1) -> np.ndarray:
        """Joint positions drawn uniformly inside the ranges, ``margin`` (fraction) from the ends.

        Returns an array of shape ``(size, 3)`` in ``(mm, deg, deg)``.
        """
        span = self.upper_array - self.lower_array
        return rng.uniform(self.lower_array + margin * span, self.upper_array - margin * span, size=(size, 3))
