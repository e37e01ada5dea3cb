"""Table 1 of Pari & González (ICIAR 2006), transcribed from the paper (predictive law).

The values are those of ``/work/shared/spec/paper.md`` section 6, one row per index and
algorithm, in the paper's column order: 2, 3, 4, 5 points without added noise, then 2, 3, 4, 5
points with Gaussian noise of 0.5 px. "Without noise" means the detection error alone.

The absolute numbers depend on the paper's rig (units, geometry, trajectories) and are not
expected to match a simulation; the orderings and ratios between algorithms are what a
reproduction compares (see :func:`agents.experiments.report.rank_agreement`).
"""

from __future__ import annotations

#: The paper's algorithms, in the paper's order.
ALGORITHMS = ("3LAST", "3+REL", "10LASTW", "10+REL", "FUNDMAT", "BROYDEN", "RLS", "KALMAN")

#: Point counts of the paper's columns.
POINTS = (2, 3, 4, 5)

#: Added noise of the paper's "noisy" columns (px).
PAPER_NOISE_STD = 0.5

#: (index name, algorithm) -> 2, 3, 4, 5 points without noise, then with 0.5 px noise.
TABLE_1: dict[tuple[str, str], tuple[float, ...]] = {
    ("index_0", "3LAST"): (16.6, 17.9, 18.6, 18.5, 20.4, 21.8, 21.5, 22.1),
    ("index_0", "3+REL"): (16.8, 18.2, 18.0, 17.8, 17.2, 21.0, 19.6, 22.0),
    ("index_0", "10LASTW"): (16.5, 17.5, 17.9, 17.7, 18.4, 17.8, 20.7, 19.9),
    ("index_0", "10+REL"): (16.5, 17.7, 17.9, 17.7, 18.5, 20.9, 19.4, 21.4),
    ("index_0", "FUNDMAT"): (16.5, 17.5, 17.7, 17.6, 16.6, 17.7, 17.9, 17.7),
    ("index_0", "BROYDEN"): (16.4, 18.2, 18.7, 17.8, 16.9, 19.6, 22.8, 19.0),
    ("index_0", "RLS"): (16.5, 17.7, 18.1, 17.7, 16.7, 18.8, 18.4, 18.4),
    ("index_0", "KALMAN"): (16.0, 17.3, 17.7, 17.6, 17.4, 18.0, 18.7, 18.5),
    ("index_1", "3LAST"): (3.43, 3.48, 3.68, 3.63, 2.22, 2.55, 2.29, 2.39),
    ("index_1", "3+REL"): (3.68, 3.47, 3.44, 3.42, 3.60, 2.45, 3.66, 2.40),
    ("index_1", "10LASTW"): (3.40, 3.37, 3.37, 3.37, 3.39, 3.57, 2.92, 3.40),
    ("index_1", "10+REL"): (3.37, 3.32, 3.34, 3.35, 3.18, 2.42, 3.44, 2.49),
    ("index_1", "FUNDMAT"): (3.35, 3.33, 3.34, 3.35, 3.36, 3.34, 3.31, 3.34),
    ("index_1", "BROYDEN"): (3.37, 3.43, 3.66, 3.38, 3.34, 2.86, 3.84, 3.32),
    ("index_1", "RLS"): (3.34, 3.31, 3.38, 3.34, 3.44, 3.59, 3.49, 3.44),
    ("index_1", "KALMAN"): (3.37, 3.41, 3.48, 3.42, 3.65, 3.53, 3.39, 3.46),
    ("index_2", "3LAST"): (0.77, 0.98, 1.84, 0.99, 7.08, 5.70, 5.34, 5.55),
    ("index_2", "3+REL"): (0.94, 0.67, 0.58, 0.41, 1.88, 5.66, 1.97, 5.36),
    ("index_2", "10LASTW"): (0.59, 0.33, 0.39, 0.34, 4.11, 0.78, 4.99, 3.65),
    ("index_2", "10+REL"): (0.46, 0.69, 0.53, 0.37, 4.14, 6.01, 2.97, 5.14),
    ("index_2", "FUNDMAT"): (0.42, 0.50, 0.38, 0.29, 0.45, 0.60, 0.45, 0.29),
    ("index_2", "BROYDEN"): (0.38, 0.80, 1.60, 0.45, 1.42, 3.64, 6.19, 2.38),
    ("index_2", "RLS"): (0.50, 0.43, 0.58, 0.34, 1.17, 2.81, 1.06, 1.17),
    ("index_2", "KALMAN"): (0.21, 0.42, 0.62, 0.56, 3.45, 1.63, 1.73, 1.58),
}


def paper_value(index_name: str, algorithm: str, points: int, noise_std: float) -> float | None:
    """The paper's Table 1 value for a cell, or None where the paper has none.

    Parameters
    ----------
    index_name : str
        ``"index_0"``, ``"index_1"`` or ``"index_2"``.
    algorithm : str
        One of :data:`ALGORITHMS`; other agents (ORACLE, learned policies) give None.
    points : int
        Number of dots, 2..5.
    noise_std : float
        Added noise (px): 0 is the paper's "without noise", 0.5 its noisy runs; any other
        level gives None.
    """
    row = TABLE_1.get((index_name, algorithm))
    if row is None or points not in POINTS:
        return None
    if noise_std == 0.0:
        offset = 0
    elif abs(noise_std - PAPER_NOISE_STD) < 1e-9:
        offset = len(POINTS)
    else:
        return None
    return row[offset + POINTS.index(points)]
