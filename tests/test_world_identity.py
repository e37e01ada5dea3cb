"""Common random numbers across refactors: seeded episodes match a stored reference, value for value.

The reference (``tests/data/world_episodes.npz``) holds every value of a set of seeded episodes:
every observation array, reward, flag and info value and the privileged ``future_desired``, plus
the env's weak calibration and noise measurement. Every case runs two seeded episodes (the
second from the first's stream, without a seed) under seeded actions. Integers, flags, texts
and the structure (keys, dtypes, shapes) must match exactly; floating-point values to a relative
1e-10 (and 1e-10 absolute). The tolerance is there because the reference must hold on any
machine: BLAS kernels differ between CPUs (run with ``OPENBLAS_CORETYPE=Haswell`` on a newer CPU
and matrix-vector products change in their last bits), so a bit-for-bit digest failed on a
correct world; any real change of the world (a noise draw, a kinematic term, a step rule) moves
values by far more. (The true Jacobian is left out: it is computed from the stage's one
kinematic description and checked against finite differences in
``tests/test_world_geometry.py``.)

History: the digests this replaces were made from main before the world was recomposed into
stage, measurement and task (issue 11); the recomposed world passed them unchanged, and so did
every later speed-up of the world. They were written once more when the reward's per-dot
distance changed from ``math.hypot`` to ``sqrt(du^2 + dv^2)`` (rewards moved by at most 3e-14
px). The values were written from the world that passed the last digests, by running this
module as a script: ``python -m tests.test_world_identity --write``. A change of the world that
is meant to change results (a new version of the env) must say so and write a new reference.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import vs_gym

REFERENCE = Path(__file__).parent / "data" / "world_episodes.npz"
#: Tolerance of floating-point values (relative and absolute; see the module docstring).
FLOAT_TOLERANCE = 1e-10
TRACKING, POSITIONING = vs_gym.ENV_IDS
SHORT = {"n_trajectories": 2, "points_per_trajectory": 5}

#: One spec per registered noise model (all non-default options), and the paper's two levels.
NOISE_SPECS = (
    "0",
    "0.5",
    "contaminated(p=0.3,outlier=5)",
    "student_t(nu=3,scale=0.5)",
    "gaussian_mixture(p=0.3,std=0.5,wide_std=5)",
    "alpha_stable(alpha=1.5,scale=0.35)",
    "contaminated_gaussian(inlier_std=0.5,outlier_probability=0.3,outlier_std=5)",
)


def cases() -> dict[str, dict]:
    """Name -> env keyword arguments (env id under ``"id"``) of every case."""
    result = {}
    for env_id in vs_gym.ENV_IDS:
        short = SHORT if env_id == TRACKING else {}
        label = env_id.split("/")[1]
        for spec in NOISE_SPECS:
            result[f"{label} {spec}"] = {"id": env_id, "noise_model": spec, **short}
        result[f"{label} teach_noise"] = {"id": env_id, "noise_std": 0.5, "teach_noise": True, **short}
        result[f"{label} action_delay"] = {"id": env_id, "noise_std": 0.5, "action_delay": 2, **short}
        result[f"{label} 3 points detection_std"] = {"id": env_id, "n_points": 3, "detection_std": 0.3, **short}
        result[f"{label} rendered"] = {
            "id": env_id,
            "feature_mode": "rendered",
            "noise_std": 0.5,
            **({"n_trajectories": 1, "points_per_trajectory": 3} if env_id == TRACKING else {}),
        }
    return result


def _collect(values: dict[str, list], value) -> None:
    """Append ``value`` to ``values``: numbers by kind, and its structure (and any text) to ``"text"``."""
    text = values["text"]
    if isinstance(value, dict):
        for key in sorted(value):
            text.append(f"key {key}")
            _collect(values, value[key])
    elif isinstance(value, np.ndarray):
        text.append(f"array {value.dtype} {value.shape}")
        kind = "float" if value.dtype.kind == "f" else "flag" if value.dtype.kind == "b" else None
        if kind is None and value.dtype.kind in "iu":
            kind = "integer"
        if kind is None:
            text.extend(str(entry) for entry in value.ravel())
        else:
            values[kind].extend(value.ravel().tolist())
    elif isinstance(value, (bool, np.bool_)):
        text.append("flag")
        values["flag"].append(bool(value))
    elif isinstance(value, (int, np.integer)):
        text.append("integer")
        values["integer"].append(int(value))
    elif isinstance(value, (float, np.floating)):
        text.append("float")
        values["float"].append(float(value))
    elif isinstance(value, (tuple, list)):
        text.append(f"sequence {len(value)}")
        for entry in value:
            _collect(values, entry)
    else:
        text.append(repr(value))


def episode_values(options: dict) -> dict[str, np.ndarray]:
    """Every value of two seeded episodes of a case (see the module docstring), by kind.

    Returns ``"float"``, ``"integer"`` and ``"flag"`` arrays in the order met, and ``"text"``:
    the structure (keys, dtypes, shapes) and the texts, as one JSON string.
    """
    options = dict(options)
    env_id = options.pop("id")
    rendered = options.get("feature_mode") == "rendered"
    env = gym.make(env_id, **options)
    values = {"float": [], "integer": [], "flag": [], "text": []}
    rng = np.random.default_rng(12345)
    steps = 8 if rendered else 40
    for episode, seed in enumerate((3, None)):
        observation, info = env.reset(seed=seed)
        _collect(values, (observation, info))
        for _ in range(steps):
            # Large moves, so that some episodes lose a dot (the termination path).
            action = (rng.uniform(-1.0, 1.0, 3) * (1.0 + episode)).astype(np.float32)
            observation, reward, terminated, truncated, info = env.step(action)
            _collect(values, (observation, reward, terminated, truncated, info))
            _collect(values, env.unwrapped.future_desired(2))
            if terminated or truncated:
                break
    if not rendered:
        _collect(values, env.unwrapped.calibrate(n_poses=10, seed=1).fundamental_matrix)
        _collect(values, env.unwrapped.measure_noise(n_frames=5, seed=2))
    env.close()
    return {
        "float": np.array(values["float"], dtype=np.float64),
        "integer": np.array(values["integer"], dtype=np.int64),
        "flag": np.array(values["flag"], dtype=bool),
        "text": np.array(json.dumps(values["text"])),
    }


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE) as stored:
        return {key: stored[key] for key in stored.files}


@pytest.mark.parametrize("name", sorted(cases()))
def test_seeded_episodes_match_the_stored_reference(name, reference):
    values = episode_values(cases()[name])
    assert json.loads(str(values["text"])) == json.loads(str(reference[f"{name}/text"]))
    np.testing.assert_array_equal(values["integer"], reference[f"{name}/integer"])
    np.testing.assert_array_equal(values["flag"], reference[f"{name}/flag"])
    np.testing.assert_allclose(values["float"], reference[f"{name}/float"], rtol=FLOAT_TOLERANCE, atol=FLOAT_TOLERANCE)


def test_the_tolerance_tells_apart_episodes_that_differ_by_a_small_noise(reference):
    """The comparison is not vacuous: 0.5 px of added noise, or another seed, fails it."""
    quiet = episode_values(cases()["StereoTracking-v0 0"])
    noisy = reference["StereoTracking-v0 0.5/float"]
    assert quiet["float"].shape == noisy.shape
    assert not np.allclose(quiet["float"], noisy, rtol=FLOAT_TOLERANCE, atol=FLOAT_TOLERANCE)
    options = dict(cases()["StereoTracking-v0 0.5"], noise_model="gaussian(std=0.5000001)")
    slightly_noisier = episode_values(options)["float"]
    assert not np.allclose(slightly_noisier, noisy, rtol=FLOAT_TOLERANCE, atol=FLOAT_TOLERANCE)


if __name__ == "__main__":
    if "--write" in sys.argv:
        REFERENCE.parent.mkdir(exist_ok=True)
        stored = {
            f"{name}/{kind}": array
            for name, options in cases().items()
            for kind, array in episode_values(options).items()
        }
        np.savez_compressed(REFERENCE, **stored)
        print(f"wrote {REFERENCE}")
