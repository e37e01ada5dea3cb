"""Added feature noise: what the paper adds on top of the detection error, and beyond.

A noise model is one small frozen class with a ``sample(rng, shape)`` method returning additive
pixel noise, whose last axis is a feature vector (``(u, v)`` pairs, one per dot detection). The
paper's noisy runs use :class:`GaussianNoise` with a standard deviation of 0.5 px. The other
models are the non-Gaussian noises of the robust-estimation literature (issue 9's scenarios):
gross detection errors (:class:`ContaminatedNoise`), heavy tails (:class:`StudentTNoise`), the
two-component Gaussian mixture and the symmetric alpha-stable noise of the
maximum-correntropy Kalman filter papers (:class:`GaussianMixtureNoise`,
:class:`AlphaStableNoise`).

Names and specs. Every model is registered under a name and built from a spec text by
:func:`make_noise`: ``"0.5"`` (Gaussian of std 0.5 px), ``"gaussian(std=0.5)"``,
``"contaminated(p=0.02,outlier=5)"``, ``"student_t(nu=3,scale=0.5)"``; ``model.spec`` is the
canonical text (a label for tables; :func:`make_noise` of it rebuilds an equal model).
:func:`register_noise` adds a model; :func:`available_noise` lists the names.

Common random numbers. Every model draws a fixed number of random variates per measurement,
whatever the poses and its parameters' values, so two runs on one seed see the same noise
realisation (a model with a larger std scales the same standard draws).
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, fields

import numpy as np

from vs_gym.validation import check_choice, check_number, parse_spec, register_class

__all__ = [
    "AlphaStableNoise",
    "ContaminatedGaussianNoise",
    "ContaminatedNoise",
    "GaussianMixtureNoise",
    "GaussianNoise",
    "NoiseModel",
    "StudentTNoise",
    "available_noise",
    "make_noise",
    "register_noise",
]


def _number_text(value) -> str:
    """A number as spec text: ``5`` not ``5.0``, 12 significant digits."""
    return format(float(value), ".12g")


def _pairs_shape(shape) -> tuple:
    """``shape`` as a tuple whose last axis holds ``(u, v)`` pairs, or ValueError."""
    shape = (shape,) if isinstance(shape, (int, np.integer)) else tuple(shape)
    if not shape or shape[-1] % 2:
        raise ValueError(f"the last axis of a noise sample must hold (u, v) pairs (even length), got shape {shape}")
    return shape


class NoiseModel:
    """Interface of an additive feature-noise model (px).

    A subclass is a frozen dataclass whose fields are its spec options, sets :attr:`name`,
    validates its fields in ``__post_init__`` (with :mod:`vs_gym.validation`) and implements
    :meth:`sample`, drawing a fixed number of variates per coordinate.
    """

    #: The registry name of the model (the spec's ``NAME``).
    name: str = ""
    #: The options :attr:`spec` always shows (None: all); the others only when not at their default.
    shown_options: tuple | None = None

    @property
    def coordinate_std(self) -> float:
        """Standard deviation of one coordinate's noise (px); ``inf`` where it does not exist."""
        raise NotImplementedError

    @property
    def std(self) -> float:
        """:attr:`coordinate_std`, for v0.1's callers; a model with a ``std`` option shadows it with that option."""
        return self.coordinate_std

    @property
    def adds_nothing(self) -> bool:
        """Whether every sample is zero, so that a stream of its own need not be drawn (False unless known)."""
        return False

    @property
    def spec(self) -> str:
        """Canonical spec text: the name and its options, in the constructor's order (numbers as ``%.12g``).

        The options of :attr:`shown_options` always, the others where they differ from their
        defaults; ``make_noise(model.spec) == model``.
        """
        options = {}
        for field in fields(self):
            value = getattr(self, field.name)
            if self.shown_options is None or field.name in self.shown_options or value != field.default:
                options[field.name] = _number_text(value) if isinstance(value, (int, float)) else value
        if not options:
            return self.name
        return f"{self.name}({','.join(f'{key}={value}' for key, value in options.items())})"

    def sample(self, rng: np.random.Generator, shape) -> np.ndarray:
        """Draw additive noise of the given shape (px); the last axis holds ``(u, v)`` pairs."""
        raise NotImplementedError

    def _check(self, option: str, value, *args, **kwargs) -> float:
        return check_number(f"{self.name}: {option}", value, *args, **kwargs)


@dataclass(frozen=True)
class GaussianNoise(NoiseModel):
    """Independent zero-mean Gaussian noise on every coordinate.

    Parameters
    ----------
    std : float
        Standard deviation (px), at least 0. 0.5 in the paper's noisy experiments.

    Its spec is the bare number, ``f"{std:g}"`` (``"0"``, ``"0.5"``).
    """

    std: float = 0.5
    name = "gaussian"

    def __post_init__(self):
        object.__setattr__(self, "std", self._check("std", self.std, low=0, unit="px"))

    @property
    def coordinate_std(self) -> float:
        return self.std

    @property
    def spec(self) -> str:
        return f"{self.std:g}"

    @property
    def adds_nothing(self) -> bool:
        return self.std == 0

    def sample(self, rng, shape):
        """Draw ``N(0, std^2)`` noise of the given shape (px).

        The standard normals are drawn even when ``std`` is 0, so that a run with and a run
        without noise on the same seed consume the random stream alike.
        """
        noise = rng.standard_normal(size=shape)
        noise *= self.std
        return noise


@dataclass(frozen=True)
class ContaminatedNoise(NoiseModel):
    """Gaussian noise plus gross detection errors of a fixed size (a mis-detected blob).

    Each dot detection (both of its coordinates together) is, with probability ``p``,
    displaced by exactly ``outlier`` px in a direction drawn uniformly on the circle, on top of
    the Gaussian noise of standard deviation ``std`` on every coordinate. A fixed size makes
    the scenario's outliers exactly what it says ("2% of detections off by 5 px").

    Parameters
    ----------
    p : float
        Probability in [0, 1] that a detection is an outlier. Default 0.02.
    outlier : float
        Size of an outlier's displacement (px), >= 0. Default 5.
    std : float
        Standard deviation of the Gaussian noise of every coordinate (px), >= 0. Default 0.5.

    Draws per dot: two standard normals, one uniform (outlier or not) and one uniform (the
    direction), whatever ``p``.
    """

    p: float = 0.02
    outlier: float = 5.0
    std: float = 0.5
    name = "contaminated"
    shown_options = ("p", "outlier")

    def __post_init__(self):
        object.__setattr__(self, "p", self._check("p", self.p, 0, 1))
        object.__setattr__(self, "outlier", self._check("outlier", self.outlier, low=0, unit="px"))
        object.__setattr__(self, "std", self._check("std", self.std, low=0, unit="px"))

    @property
    def coordinate_std(self) -> float:
        """Std of one coordinate (px): a displacement of length L in a uniform direction has L^2 / 2 per axis."""
        return math.sqrt(self.std**2 + self.p * self.outlier**2 / 2.0)

    def sample(self, rng, shape):
        shape = _pairs_shape(shape)
        noise = rng.standard_normal(size=shape)
        noise *= self.std
        pairs = shape[:-1] + (shape[-1] // 2,)
        is_outlier = rng.random(size=pairs) < self.p
        angle = rng.uniform(0.0, 2.0 * math.pi, size=pairs)
        displacement = np.where(is_outlier, self.outlier, 0.0)
        paired = noise.reshape(pairs + (2,))
        paired[..., 0] += displacement * np.cos(angle)
        paired[..., 1] += displacement * np.sin(angle)
        return noise


@dataclass(frozen=True)
class StudentTNoise(NoiseModel):
    """Heavy-tailed noise: every coordinate ``scale * T`` with ``T`` Student's t of ``nu`` degrees of freedom.

    Parameters
    ----------
    nu : float
        Degrees of freedom, > 0 (the variance is finite for nu > 2). Default 3.
    scale : float
        Scale (px), >= 0. Default 0.5.

    One Student-t variate per coordinate (numpy's ``standard_t``).
    """

    nu: float = 3.0
    scale: float = 0.5
    name = "student_t"

    def __post_init__(self):
        object.__setattr__(self, "nu", self._check("nu", self.nu, low=0, low_open=True))
        object.__setattr__(self, "scale", self._check("scale", self.scale, low=0, unit="px"))

    @property
    def coordinate_std(self) -> float:
        return self.scale * math.sqrt(self.nu / (self.nu - 2.0)) if self.nu > 2 else math.inf

    def sample(self, rng, shape):
        noise = rng.standard_t(self.nu, size=shape)
        noise *= self.scale
        return noise


@dataclass(frozen=True)
class GaussianMixtureNoise(NoiseModel):
    """Two-component Gaussian mixture per dot detection, the non-Gaussian noise of the MCKF papers.

    Each dot detection (both coordinates together) comes from the nominal component
    ``N(0, std^2)`` with probability ``1 - p`` and from the wide one ``N(0, wide_std^2)`` with
    probability ``p``.

    Parameters
    ----------
    p : float
        Weight of the wide component, in [0, 1]. Default 0.1.
    std : float
        Standard deviation of the nominal component (px), >= 0. Default 0.5.
    wide_std : float
        Standard deviation of the wide component (px), >= 0. Default 5.

    Why these defaults: the maximum-correntropy Kalman filter literature (Chen, Liu, Zhao and
    Principe, "Maximum correntropy Kalman filter", Automatica 76, 2017; Izanloo et al., 2016)
    tests its filters on mixtures of this form, a nominal Gaussian with weight about 0.9 and a
    rare one with two orders of magnitude more variance. Scaled to this rig: the paper's
    0.5 px as the nominal noise, ten times the std (100 times the variance) for the wide one,
    weight 0.1. The component is drawn per dot, as a mis-detection moves both coordinates.
    Draws per dot: two standard normals and one uniform.
    """

    p: float = 0.1
    std: float = 0.5
    wide_std: float = 5.0
    name = "gaussian_mixture"

    def __post_init__(self):
        object.__setattr__(self, "p", self._check("p", self.p, 0, 1))
        object.__setattr__(self, "std", self._check("std", self.std, low=0, unit="px"))
        object.__setattr__(self, "wide_std", self._check("wide_std", self.wide_std, low=0, unit="px"))

    @property
    def coordinate_std(self) -> float:
        """Std of one coordinate of the mixture (px)."""
        return math.sqrt((1.0 - self.p) * self.std**2 + self.p * self.wide_std**2)

    def sample(self, rng, shape):
        shape = _pairs_shape(shape)
        noise = rng.standard_normal(size=shape)
        wide = rng.random(size=shape[:-1] + (shape[-1] // 2,)) < self.p
        noise *= np.where(np.repeat(wide, 2, axis=-1), self.wide_std, self.std)
        return noise


@dataclass(frozen=True)
class AlphaStableNoise(NoiseModel):
    """Symmetric alpha-stable noise on every coordinate (impulsive, infinite variance for alpha < 2).

    Each coordinate is ``scale * S`` with ``S`` standard symmetric alpha-stable (characteristic
    function ``exp(-|t|^alpha)``, ``scipy.stats.levy_stable(alpha, 0)``), drawn by the
    Chambers-Mallows-Stuck formula from one uniform angle and one exponential variate::

        U ~ Uniform(-pi/2, pi/2), W ~ Exp(1)
        S = sin(alpha U) / cos(U)^(1/alpha) * (cos((1 - alpha) U) / W)^((1 - alpha) / alpha)

    (``S = tan(U)``, Cauchy, at alpha = 1; at alpha = 2, ``N(0, 2)``: Gaussian of std
    ``scale * sqrt(2)``).

    Parameters
    ----------
    alpha : float
        Characteristic exponent in (0, 2]. Default 1.5.
    scale : float
        Scale (px), >= 0. Default 0.35 (at alpha = 2 that is a Gaussian of std 0.5 px, the
        paper's level).

    Why these defaults: the MCKF and generalised-correntropy papers (Chen et al., Automatica
    2017; Chen, Xing, Zhao, Zheng and Principe, "Generalized correntropy for robust adaptive
    filtering", IEEE TSP 2016) model impulsive noise as symmetric alpha-stable (skewness
    beta = 0: a detection error has no preferred sign), with alpha between about 1.2 and 1.8;
    1.5 is the middle of that range. The scale keeps the bulk of the noise at the paper's
    0.5 px level, so the scenario differs from the Gaussian one by its tails only.
    """

    alpha: float = 1.5
    scale: float = 0.35
    name = "alpha_stable"

    def __post_init__(self):
        object.__setattr__(self, "alpha", self._check("alpha", self.alpha, 0, 2, low_open=True))
        object.__setattr__(self, "scale", self._check("scale", self.scale, low=0, unit="px"))

    @property
    def coordinate_std(self) -> float:
        return self.scale * math.sqrt(2.0) if self.alpha == 2 else math.inf

    def sample(self, rng, shape):
        angle = rng.uniform(-0.5 * math.pi, 0.5 * math.pi, size=shape)
        exponential = rng.standard_exponential(size=shape)
        alpha = self.alpha
        if alpha == 1.0:
            standard = np.tan(angle)
        else:
            standard = (
                np.sin(alpha * angle)
                / np.cos(angle) ** (1.0 / alpha)
                * (np.cos((1.0 - alpha) * angle) / exponential) ** ((1.0 - alpha) / alpha)
            )
        standard *= self.scale
        return standard


@dataclass(frozen=True)
class ContaminatedGaussianNoise(NoiseModel):
    """Gaussian noise with a fraction of outliers drawn from a much wider Gaussian (v0.1's outlier model).

    Each dot detection (both of its coordinates together) is an outlier with probability
    ``outlier_probability``; its noise then has standard deviation ``outlier_std`` instead of
    ``inlier_std``. The same distribution as :class:`GaussianMixtureNoise`; kept under its name
    for the scripts written against v0.1. :class:`ContaminatedNoise` (``"contaminated"``) is the
    model with outliers of a fixed size.

    Parameters
    ----------
    inlier_std : float
        Standard deviation of ordinary detections (px). Default 0.5.
    outlier_probability : float
        Probability in [0, 1] that a detection is an outlier. Default 0.02.
    outlier_std : float
        Standard deviation of outliers (px). Default 5.
    """

    inlier_std: float = 0.5
    outlier_probability: float = 0.02
    outlier_std: float = 5.0
    name = "contaminated_gaussian"

    def __post_init__(self):
        object.__setattr__(self, "inlier_std", self._check("inlier_std", self.inlier_std, low=0, unit="px"))
        object.__setattr__(
            self, "outlier_probability", self._check("outlier_probability", self.outlier_probability, 0, 1)
        )
        object.__setattr__(self, "outlier_std", self._check("outlier_std", self.outlier_std, low=0, unit="px"))

    @property
    def coordinate_std(self) -> float:
        """Overall standard deviation of the mixture (px)."""
        return self._mixture.coordinate_std

    std = coordinate_std

    @property
    def _mixture(self) -> GaussianMixtureNoise:
        return GaussianMixtureNoise(self.outlier_probability, self.inlier_std, self.outlier_std)

    def sample(self, rng, shape):
        """Draw mixture noise of the given shape (px); the last axis holds (u, v) pairs."""
        return self._mixture.sample(rng, shape)


_REGISTRY: dict[str, type] = {}


def register_noise(name: str, cls: type, replace: bool = False) -> None:
    """Register a noise model class under ``name`` for :func:`make_noise`.

    Parameters
    ----------
    name : str
        The spec's ``NAME`` (a Python identifier).
    cls : type
        A :class:`NoiseModel` subclass whose constructor keywords are the spec's options.
    replace : bool
        Whether an existing registration may be replaced. Default False.

    Raises
    ------
    ValueError
        If ``name`` is not an identifier, ``cls`` is not a NoiseModel subclass, or the name is
        taken (and ``replace`` is False).
    """
    register_class(_REGISTRY, name, cls, NoiseModel, "noise model", replace)


def available_noise() -> list[str]:
    """The registered noise model names, sorted."""
    return sorted(_REGISTRY)


for _model in (GaussianNoise, ContaminatedNoise, StudentTNoise, GaussianMixtureNoise, AlphaStableNoise):
    register_noise(_model.name, _model)
register_noise(ContaminatedGaussianNoise.name, ContaminatedGaussianNoise)


def make_noise(spec, name: str = "noise") -> NoiseModel:
    """The noise model of a spec.

    Parameters
    ----------
    spec : NoiseModel, float or str
        A model (returned as is); a number, the std of Gaussian noise (px); or spec text: a
        number (``"0.5"``) or ``"NAME(key=value, ...)"`` with a registered name
        (:func:`available_noise`) and that model's constructor options.
    name : str
        The argument's name in error messages (``"noise_std"``, ``"--noise"``).

    Returns
    -------
    NoiseModel

    Raises
    ------
    ValueError
        For a negative or non-finite std, an unknown name (the message lists the valid ones),
        an unknown option (the message lists the model's options) or a bad option value.

    Examples
    --------
    >>> make_noise("contaminated(p=0.02,outlier=5)").spec
    'contaminated(p=0.02,outlier=5)'
    >>> make_noise(0.5).spec
    '0.5'
    """
    if isinstance(spec, NoiseModel):
        return spec
    if isinstance(spec, str):
        try:
            number = float(spec)
        except ValueError:
            number = None
        if number is not None:
            return GaussianNoise(check_number(name, number, low=0, unit="px"))
        model_name, options = parse_spec(spec, name)
        check_choice(f"{name} model", model_name, available_noise())
        cls = _REGISTRY[model_name]
        accepted = [parameter for parameter in inspect.signature(cls).parameters]
        unknown = sorted(set(options) - set(accepted))
        if unknown:
            raise ValueError(
                f"{name}: {model_name} has no option {', '.join(unknown)}; its options are {', '.join(accepted)}"
            )
        return cls(**options)
    return GaussianNoise(check_number(name, spec, low=0, unit="px"))
