"""Control laws: from a Jacobian, the features and the references to a joint step.

Every law uses the pseudo-inverse ``J^+ = (J^T J)^-1 J^T`` (paper section 2.3), computed by a
truncated SVD (:func:`agents.linalg.safe_solve`) so that an ill-conditioned estimate gives a
bounded step rather than a wild one.

A law is a small object with :meth:`ControlLaw.joint_step` and :meth:`ControlLaw.reset`; it may
keep state between steps of one episode (a filter), one row per env of the batch it steps, so
every agent gets its own instance from :func:`make_law`. A law that reads anything beyond the
observation (the future references) is *privileged* (:attr:`ControlLaw.privileged`) and is marked so in every table.

The laws, by spec (``make_law("filtered(window=6)")``):

===================  ==========  ==============================================================
law                  privileged  what it aims at
===================  ==========  ==============================================================
predictive           no          the linear extrapolation ``2 s*_k - s*_{k-1}`` (paper eq. 11)
proportional         no          the current reference ``s*_k``
filtered             no          a gated quadratic extrapolation of the references, from a
                                 feature filter's estimate of ``s_k``
feedforward          YES         the next taught reference ``s*_{k+1}``, read in advance
delay-compensating   no          eq. 11 for a command applied ``delay`` periods late
===================  ==========  ==============================================================
"""

from __future__ import annotations

import inspect
import math

import numpy as np

from agents.batch import BatchState
from agents.context import channel_rows
from agents.linalg import batched_safe_solve, einsum
from vs_gym.validation import check_integer, check_number, parse_spec

__all__ = [
    "LAWS",
    "ControlLaw",
    "DelayCompensatingLaw",
    "FeedforwardLaw",
    "FilteredLaw",
    "PredictiveLaw",
    "ProportionalLaw",
    "ReferencePredictor",
    "is_privileged",
    "law_options",
    "make_law",
]


def _check_gain(gain) -> float:
    return check_number("gain", gain, 0.0, 2.0, low_open=True, high_open=True)


def _solve(jacobian, target) -> np.ndarray:
    """``J^+ target`` for a batch: (k, m, n) and (k, m) to (k, n), NaN where J is unusable."""
    return batched_safe_solve(jacobian, target[:, :, None])[:, :, 0]


class ControlLaw(BatchState):
    """Interface: ``joint_step(J, features, joints, desired, previous_desired) -> dq``, for a batch of envs.

    A law steps a batch of ``n_envs`` envs as arrays; a stateful law keeps its state per env
    (arrays of leading axis ``n_envs``, named in ``state``), and :meth:`forget` clears the
    rows of the envs that start an episode. A single env is a batch of one, and
    :meth:`joint_step` also takes one env's arrays.
    """

    name: str = ""
    #: Whether the law reads ground truth or the future (never true for the paper's laws).
    privileged: bool = False

    def reset(self) -> None:
        """Forget what was learnt in an episode, in every env (a stateless law has nothing to forget)."""
        self.resize(self.n_envs)

    def joint_step(self, jacobian, features, joints, desired, previous_desired, envs=None):
        """Joint steps ``(mm, deg, deg)`` towards the references.

        Parameters
        ----------
        jacobian : ndarray, shape (k, m, n) or (m, n)
            The estimates in use (px/mm, px/deg), one per env of ``envs``; or one env's.
        features : ndarray, shape (k, m) or (m,)
            Measured features ``s_k`` (px).
        joints : ndarray, shape (k, n) or (n,)
            Encoder readings ``q_k`` (mm, deg, deg).
        desired, previous_desired : ndarray, shape (k, m) or (m,)
            The current and the previous reference ``s*_k``, ``s*_{k-1}`` (px).
        envs : ndarray of int, optional
            The envs of the rows (their state rows for a stateful law); None: every env.

        Returns
        -------
        ndarray, shape (k, n), NaN rows where J is unusable; or for one env's arrays one
        step (n,), None if J is unusable.
        """
        if np.ndim(jacobian) == 2:
            batch = (np.asarray(value, dtype=float)[None] for value in (features, joints, desired, previous_desired))
            step = self._joint_steps(np.asarray(jacobian, dtype=float)[None], *batch, envs)[0]
            return step if np.isfinite(step).all() else None
        return self._joint_steps(jacobian, features, joints, desired, previous_desired, envs)

    def _joint_steps(self, jacobian, features, joints, desired, previous_desired, envs) -> np.ndarray:
        """The batched law: (k, n) steps, NaN rows where J is unusable."""
        raise NotImplementedError


class PredictiveLaw(ControlLaw):
    """The paper's eq. 11 as the project reads it:

    ``q_{k+1} = q_k + J_k^+ [gain (s*_k - s_k) + (s*_k - s*_{k-1})]``

    i.e. aim at the linear extrapolation ``2 s*_k - s*_{k-1}`` of the reference, since the
    reference will have moved on by the time the step is made. ``gain = 1`` is the paper's law
    (the gain on the error term is the project's generalisation). With a constant reference it
    is the proportional law.

    Parameters
    ----------
    gain : float
        Gain on the feature error, in (0, 2). Default 1 (the paper's law).
    """

    name = "predictive"

    def __init__(self, gain: float = 1.0):
        self.gain = _check_gain(gain)

    def _joint_steps(self, jacobian, features, joints, desired, previous_desired, envs):
        return _solve(jacobian, self.gain * (desired - features) + (desired - previous_desired))


class ProportionalLaw(ControlLaw):
    """``q_{k+1} = q_k + gain J_k^+ (s*_k - s_k)``: the classic law, no prediction.

    Parameters
    ----------
    gain : float
        In (0, 2); 1 moves onto the current reference in one step if J is exact. Default 1.
    """

    name = "proportional"

    def __init__(self, gain: float = 1.0):
        self.gain = _check_gain(gain)

    def _joint_steps(self, jacobian, features, joints, desired, previous_desired, envs):
        return self.gain * _solve(jacobian, desired - features)


def extrapolation_weights(length: int, degree: int) -> np.ndarray:
    """Weights ``c`` (length,) with ``c @ points`` the least-squares polynomial's next value.

    The polynomial of ``degree`` fitted to ``length`` equally spaced points (at t = 0 ..
    length - 1) and evaluated at ``t = length``. Exact for points on a polynomial of that
    degree or less: for ``length = 3, degree = 2`` it is ``(1, -3, 3)``, for ``length = 2,
    degree = 1`` the linear extrapolation ``(-1, 2)``.
    """
    times = np.arange(length, dtype=float)
    # Centred and scaled times keep the Vandermonde matrix well conditioned.
    centre, scale = 0.5 * (length - 1), max(0.5 * (length - 1), 1.0)
    vandermonde = np.vander((times - centre) / scale, degree + 1, increasing=True)
    target = np.vander(np.array([(length - centre) / scale]), degree + 1, increasing=True)[0]
    return target @ np.linalg.pinv(vandermonde)


class ReferencePredictor(BatchState):
    """Causal prediction of the next reference: a quadratic fit that restarts at a link.

    Keeps the references of the current segment (at most ``window``) and predicts the next
    one with the least-squares quadratic through them (:func:`extrapolation_weights`; linear
    with two references, constant with one). A new reference that misses its prediction by
    more than ``gate`` times the last reference step plus ``gate_floor`` (RMS over the
    coordinates, px) is read as a link to a new trajectory (a jump in the references'
    direction or speed): the segment restarts from the last reference and the new one (linked
    trajectories share their end point, so both lie on the new arc).

    Parameters
    ----------
    window : int
        Most references of the fit (>= 3). Default 10 (a longer fit averages the references'
        noise: the variance gain of the extrapolation is 1.4 at 10 points, 4.6 at 5, against
        5 for the paper's ``2 s*_k - s*_{k-1}``).
    gate : float
        Relative miss that marks a link (> 0). Default 0.7.
    gate_floor : float
        Absolute miss (px RMS, >= 0) below which no link is detected, so that the noise on
        slow references does not restart the fit. Default 1.5.

    Attributes
    ----------
    references : ndarray (N, window, m) or None
        Per env of the batch, the references of the current segment: its last ``count``
        rows, oldest first.
    count : ndarray (N,) of int
        References in each env's segment.
    prediction : ndarray (N, m) or None
        Each env's predicted next reference (NaN before its first reference).
    links : ndarray (N,) of int
        Links detected per env since its last reset.
    """

    state = ("references", "count", "prediction", "links")

    def __init__(self, window: int = 10, gate: float = 0.7, gate_floor: float = 1.5):
        self.window = check_integer("window", window, 3)
        self.gate = check_number("gate", gate, 0.0, low_open=True)
        self.gate_floor = check_number("gate_floor", gate_floor, 0.0, unit="px")
        # Row c: the weights of the fit through the last c references (right-aligned), 0 elsewhere.
        self._weights = np.zeros((window + 1, window))
        for length in range(1, window + 1):
            self._weights[length, window - length :] = extrapolation_weights(length, min(2, length - 1))
        self.resize(1)

    def reset(self) -> None:
        """Forget every reference of every env."""
        self.resize(self.n_envs)

    def update(self, reference, envs=None) -> np.ndarray:
        """Take the new references ``s*_k`` (k, m) of the envs ``envs`` and return the predictions of ``s*_{k+1}``.

        One env's reference (m,) gives its prediction (m,).
        """
        reference = np.asarray(reference, dtype=float)
        single = reference.ndim == 1
        if single:
            reference = reference[None]
        k, m = reference.shape
        if self.references is None:
            self.put("references", None, np.zeros((self.n_envs, self.window, m)))
            self.put("count", None, np.zeros(self.n_envs, int))
            self.put("links", None, np.zeros(self.n_envs, int))
            self.put("prediction", None, np.full((self.n_envs, m), np.nan))
        references, count = self.rows("references", envs), self.rows("count", envs)
        # The valid references of an env are its last `count` slots, oldest first.
        size = math.sqrt(m)
        miss = np.linalg.norm(reference - self.rows("prediction", envs), axis=1) / size
        last_step = np.linalg.norm(references[:, -1] - references[:, -2], axis=1) / size
        link = (count >= 2) & (miss > self.gate * last_step + self.gate_floor)
        # At a link the fit restarts from the last reference (linked trajectories share it).
        count = np.minimum(np.where(link, 1, count) + 1, self.window)
        references = np.concatenate([references[:, 1:], reference[:, None]], axis=1)
        prediction = einsum("ew,ewm->em", self._weights[count], references)
        self.put("references", envs, references)
        self.put("count", envs, count)
        self.put("links", envs, self.rows("links", envs) + link)
        self.put("prediction", envs, prediction)
        return prediction[0] if single else prediction


class FilteredLaw(ControlLaw):
    """Eq. 11 with two causal filters: on the measured features and on the references.

    - **Feature filter** (a fixed-gain observer): the features are predicted from the last
      estimate with the encoders' joint change and the Jacobian estimate,
      ``s^-_k = s^_{k-1} + J_k (q_k - q_{k-1})``, and corrected with the measurement,
      ``s^_k = s^-_k + feature_gain (s_k - s^-_k)``.
    - **Reference prediction** (:class:`ReferencePredictor`): the next reference ``p_{k+1}``
      from a quadratic fit of the recent references, restarted at a link between
      trajectories, instead of the linear extrapolation ``2 s*_k - s*_{k-1}``.

    Then ``dq = J^+ [(p_{k+1} - s*_k) + gain (s*_k - s^_k)]``. With exact J and features, a
    reference along a straight line at constant speed, it is the predictive law (tested).

    Parameters
    ----------
    gain : float
        Gain on the (filtered) feature error, in (0, 2). Default 1.
    feature_gain : float
        The observer's correction gain, in (0, 1]; 1 uses the measurement as is. Default 0.3.
    window, gate, gate_floor
        Of the :class:`ReferencePredictor`. Defaults 10, 0.7, 1.5 px.

    Notes
    -----
    Causal: it uses only the encoders, the measured features, the estimate and the references
    received so far. The feature filter's prediction is only as good as ``J_hat``; a poor
    estimate biases it, which the correction bounds. The first call after a reset starts the
    filter at the measurement and the references at ``previous_desired`` and ``desired``.
    Defaults: chosen with ORACLE on tuning seeds 1000-1005 (closed loop, 5 points, 0.5 px, 10
    trajectories, the env's default teaching protocol of the time; Index 2, paired) over
    ``feature_gain`` 0.2-1, ``window`` 4-20, ``gate`` 0.3-2 and ``gate_floor`` 0.5-3 px. The
    gate matters most: too loose and links are missed, too tight and noise restarts the fit.
    Estimator and law interact: a smoother law excites a windowed estimator less (FUNDMAT's
    move set then conditions worse), so judge a pair, not a law alone.
    """

    name = "filtered"

    def __init__(
        self,
        gain: float = 1.0,
        feature_gain: float = 0.3,
        window: int = 10,
        gate: float = 0.7,
        gate_floor: float = 1.5,
    ):
        self.gain = _check_gain(gain)
        self.feature_gain = check_number("feature_gain", feature_gain, 0.0, 1.0, low_open=True)
        self.predictor = ReferencePredictor(window, gate, gate_floor)
        self.reset()

    state = ("estimate", "previous_joints")
    nested = ("predictor",)

    def filter_features(self, jacobian, features, joints, envs=None) -> np.ndarray:
        """The filtered feature estimates ``s^_k`` (k, m) of the envs ``envs`` (px); (m,) for one env's arrays."""
        if np.ndim(jacobian) == 2:
            return self.filter_features(
                np.asarray(jacobian)[None], np.asarray(features)[None], np.asarray(joints)[None]
            )[0]
        features = np.asarray(features, dtype=float)
        joints = np.asarray(joints, dtype=float)
        if self.estimate is None:
            self.put("estimate", None, np.full((self.n_envs,) + features.shape[1:], np.nan))
            self.put("previous_joints", None, np.full((self.n_envs,) + joints.shape[1:], np.nan))
        previous = self.rows("estimate", envs)
        predicted = previous + einsum("erc,ec->er", jacobian, joints - self.rows("previous_joints", envs))
        estimate = predicted + self.feature_gain * (features - predicted)
        # The first call after a reset (no estimate yet), or a non-finite one, starts at the measurement.
        estimate = np.where(np.isfinite(estimate).all(axis=1)[:, None], estimate, features)
        self.put("estimate", envs, estimate)
        self.put("previous_joints", envs, joints)
        return estimate

    def _joint_steps(self, jacobian, features, joints, desired, previous_desired, envs):
        estimate = self.filter_features(jacobian, features, joints, envs)
        desired = np.asarray(desired, dtype=float)
        predictor = self.predictor
        # At an episode's first step, the previous reference (when it differs) seeds the fit.
        fresh = np.isnan(predictor.rows("prediction", envs)[:, 0]) if predictor.prediction is not None else None
        fresh = np.ones(len(desired), bool) if fresh is None else fresh
        fresh &= ~np.all(previous_desired == desired, axis=1)
        if fresh.any():
            rows = np.flatnonzero(fresh) if envs is None else envs[fresh]
            predictor.update(previous_desired[fresh], rows)
        prediction = predictor.update(desired, envs)
        return _solve(jacobian, (prediction - desired) + self.gain * (desired - estimate))


class FeedforwardLaw(ControlLaw):
    """PRIVILEGED: aims at the next taught reference, read in advance from the env.

    ``dq = J^+ [(s*_{k+1} - s*_k) + gain (s*_k - s_k)]``, with ``s*_{k+1}`` from
    ``context.reference_source(1)`` (the live env's ``future_desired``). In this task the
    controller is given one reference per period, so reading the next one is preview no real
    controller of the paper's rig has: the law is the upper bound on what prediction of the
    reference can give. With the true J and no noise it lands on the next reference exactly.

    Parameters
    ----------
    gain : float
        In (0, 2). Default 1.
    context : AgentContext
        Must carry ``reference_source`` (``AgentContext.from_env(env, privileged=True)``).
    """

    name = "feedforward"
    privileged = True

    def __init__(self, gain: float = 1.0, context=None):
        self.gain = _check_gain(gain)
        source = getattr(context, "reference_source", None)
        if not callable(source):
            raise ValueError(
                "law 'feedforward' is privileged: it needs a context with reference_source "
                "(agents.AgentContext.from_env(env, privileged=True))"
            )
        self.reference_source = source

    def _joint_steps(self, jacobian, features, joints, desired, previous_desired, envs):
        # Read live at every step: one row per env of the batch.
        upcoming = channel_rows(self.reference_source(1), self.n_envs, envs, "reference_source")
        return _solve(jacobian, (upcoming - desired) + self.gain * (desired - features))


class DelayCompensatingLaw(ControlLaw):
    """Eq. 11 for a command applied ``delay`` periods late (a Smith-predictor reading).

    The commands already sent but not yet applied will move the features by ``J^ sum(pending)``
    before the new command acts, and the reference moves on ``delay + 1`` periods by then::

        s^_{k+d}   = s_k + J_k sum_{i=1..d} dq_{k-i}                 (pending commands)
        dq_k       = J_k^+ [gain (s*_k - s^_{k+d}) + (d + 1)(s*_k - s*_{k-1})]

    With ``delay = 0`` it is the predictive law (tested). With the true J, no noise and a
    reference on a straight line at constant speed, it tracks exactly after ``d + 1`` periods.

    Parameters
    ----------
    gain : float
        In (0, 2). Default 1.
    delay : int
        Periods between a command and its application (>= 0). Default 1 (the ``latency``
        scenario).
    context : AgentContext, optional
        Its ``joint_step_limit`` lets the law scale a pending command as the agent does
        (:meth:`agents.base.ServoAgent.normalise`); without it the pending commands are taken
        as returned.

    Notes
    -----
    The commands of the initial exploration are not known to the law: the pending list
    starts empty (zero) after a reset. A step the law could not compute counts as zero.
    """

    name = "delay-compensating"

    def __init__(self, gain: float = 1.0, delay: int = 1, context=None):
        self.gain = _check_gain(gain)
        self.delay = check_integer("delay", delay, 0)
        limit = getattr(context, "joint_step_limit", None)
        self.joint_step_limit = None if limit is None else np.asarray(limit, dtype=float)
        self.reset()

    state = ("pending",)

    def _as_applied(self, step: np.ndarray) -> np.ndarray:
        if self.joint_step_limit is None:
            return step
        largest = np.abs(step / self.joint_step_limit).max(axis=1, keepdims=True)
        return np.where(largest > 1.0, step / np.maximum(largest, 1.0), step)

    def _joint_steps(self, jacobian, features, joints, desired, previous_desired, envs):
        features = np.asarray(features, dtype=float)
        count, _, n = jacobian.shape
        if self.delay:
            if self.pending is None:  # the last `delay` commands of each env, oldest first (zero at a start)
                self.put("pending", None, np.zeros((self.n_envs, self.delay, n)))
            pending = self.rows("pending", envs)
            features = features + einsum("erc,ec->er", jacobian, pending.sum(axis=1))
        target = self.gain * (desired - features) + (self.delay + 1) * (desired - previous_desired)
        step = _solve(jacobian, target)
        if self.delay:
            applied = np.where(np.isfinite(step).all(axis=1)[:, None], step, 0.0)
            self.put("pending", envs, np.concatenate([pending[:, 1:], self._as_applied(applied)[:, None]], axis=1))
        return step


_LAWS: dict[str, type[ControlLaw]] = {
    "predictive": PredictiveLaw,
    "proportional": ProportionalLaw,
    "filtered": FilteredLaw,
    "feedforward": FeedforwardLaw,
    "delay-compensating": DelayCompensatingLaw,
}
#: The valid law names.
LAWS = tuple(_LAWS)


def law_options(name: str) -> list[str]:
    """The options of law ``name`` besides ``gain`` (and the ``context`` it is given)."""
    parameters = inspect.signature(_law_class(name)).parameters
    return [option for option in parameters if option not in ("gain", "context")]


def _law_class(name: str) -> type[ControlLaw]:
    if name not in _LAWS:
        listing = "; ".join(
            f"{law}({', '.join(['gain', *law_options(law)])})" + (" [privileged]" if cls.privileged else "")
            for law, cls in _LAWS.items()
        )
        raise ValueError(f"unknown law {name!r}; valid laws and their options: {listing}")
    return _LAWS[name]


def is_privileged(spec: str) -> bool:
    """Whether the law of ``spec`` (a name or ``NAME(key=value, ...)``) reads ground truth."""
    name, _ = parse_spec(spec, "law")
    return _law_class(name).privileged


def make_law(spec: str = "predictive", gain: float = 1.0, context=None, **options) -> ControlLaw:
    """A FRESH control law from a spec: ``"predictive"``, ``"filtered(window=6,gate=0.4)"``.

    Parameters
    ----------
    spec : str
        A law name of :data:`LAWS`, optionally with options, parsed by
        :func:`vs_gym.validation.parse_spec`.
    gain : float
        The gain on the feature error, in (0, 2), unless the spec sets ``gain`` itself.
    context : AgentContext, optional
        What the agent knows; privileged laws (``feedforward``) read its ``reference_source``,
        ``delay-compensating`` its ``joint_step_limit``.
    **options
        Further options of the law (as in the spec; giving one in both is an error).

    Raises
    ------
    ValueError
        For a bad spec, an unknown law or option (the message lists the laws and their
        options), a bad value, or a privileged law without its channel.
    """
    name, spec_options = parse_spec(spec, "law")
    cls = _law_class(name)
    twice = sorted(set(spec_options) & set(options))
    if twice:
        raise ValueError(f"option(s) {twice} of law {spec!r} are given both in the spec and as keywords")
    options = {**spec_options, **options}
    gain = options.pop("gain", gain)
    valid = law_options(name)
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for law {name!r}; valid: {', '.join(['gain', *valid])}")
    if "context" in inspect.signature(cls).parameters:
        options["context"] = context
    return cls(gain, **options)
