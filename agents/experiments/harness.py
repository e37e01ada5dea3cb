"""Where environments and agents meet: build an agent for an env, run one scored episode.

:func:`make_agent` builds every agent through ``agents.make(spec, context=...)`` with an
:class:`agents.AgentContext` built from the env: exactly what a user of the real rig has (the
stage's step limit, a weakly calibrated fundamental matrix, the feature noise level measured at
rest), and the privileged channels (the true Jacobian, the future references) only for the
privileged agents and laws. :func:`run_episode` drives any agent with SB3's ``predict``
interface through one tracking episode and scores it with :mod:`vs_gym.metrics`, counting
failures instead of hiding them, and measures the Jacobian estimate itself against the truth
(the harness may read ground truth; the agents may not).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import agents
import vs_gym  # noqa: F401  (registers the environments)
from agents.laws import LAWS
from vs_gym.imaging import FEATURE_MODES
from vs_gym.metrics import (
    BatchEpisodeRecorder,
    EpisodeLog,
    EpisodeRecorder,
    StepRows,
    noise_free_index_0,
    summarize,
)
from vs_gym.noise import make_noise
from vs_gym.validation import parse_spec

__all__ = [
    "ENV_ID",
    "SEED_FREE_CONTEXT_FIELDS",
    "BatchFailed",
    "FEATURE_MODES",
    "LAWS",
    "RUNAWAY_FEATURE_ERROR_PX",
    "SB3_PREFIX",
    "check_agent_spec",
    "is_privileged",
    "make_agent",
    "make_env",
    "make_vector_env",
    "noise_spec",
    "run_batched_episodes",
    "run_episode",
    "supports_batch",
]

#: Prefix of an ``--agents`` entry naming a saved Stable-Baselines3 policy: ``SB3:path/to/run``.
SB3_PREFIX = "SB3:"

#: The environment every comparison run uses.
ENV_ID = "vs_gym/StereoTracking-v0"

#: A step whose mean centroid error exceeds this (px) counts as a runaway step. With the true
#: Jacobian the error stays below about 15 px on the default rig, even at the links between
#: trajectories; 50 px means the controller has lost the reference.
RUNAWAY_FEATURE_ERROR_PX = 50.0


# --- noise ------------------------------------------------------------------------------------
def noise_spec(spec) -> str:
    """The canonical spec text of a noise model (:func:`vs_gym.noise.make_noise`): its table label.

    >>> noise_spec(0.5), noise_spec("0"), noise_spec("contaminated(outlier=5,p=0.02)")
    ('0.5', '0', 'contaminated(p=0.02,outlier=5)')
    """
    if isinstance(spec, bool) or spec is None:
        raise ValueError(f"noise must be a number (Gaussian std, px) or a noise spec, got {spec!r}")
    return make_noise(spec.strip() if isinstance(spec, str) else spec).spec


def noise_level_px(spec: str) -> float | None:
    """The Gaussian standard deviation (px) a noise spec stands for, or None if it is not Gaussian."""
    try:
        return float(spec)
    except (TypeError, ValueError):
        return None


def make_env(
    n_points: int = 5,
    noise="0",
    feature_mode: str = "projected",
    n_trajectories: int = 50,
    teach_noise: bool = False,
    **env_options,
):
    """The tracking environment of one comparison run (``gym.make`` of :data:`ENV_ID`).

    Parameters
    ----------
    n_points : int
        Dots used as features, 2..5.
    noise : float or str
        Added noise: a Gaussian standard deviation (px) or any spec of
        :func:`vs_gym.noise.make_noise`.
    feature_mode : str
        ``"projected"`` or ``"rendered"``.
    n_trajectories : int
        Linked trajectories of the episode.
    teach_noise : bool
        Put the added noise on the taught references too (default False, the paper's protocol).
    **env_options
        Further env keywords (a scenario's: ``action_delay``, ``points_per_trajectory``,
        ``stage``; :mod:`agents.experiments.scenarios`).
    """
    return gym.make(
        ENV_ID,
        n_points=n_points,
        noise_model=noise,
        teach_noise=teach_noise,
        feature_mode=feature_mode,
        n_trajectories=n_trajectories,
        **env_options,
    )


# --- agents -----------------------------------------------------------------------------------
def is_sb3_spec(name: str) -> bool:
    """Whether an agent entry names a saved Stable-Baselines3 policy (``SB3:PATH``)."""
    return name.startswith(SB3_PREFIX)


def sb3_path(name: str) -> str:
    """The path of an ``SB3:PATH`` entry."""
    return name[len(SB3_PREFIX) :]


def describe_sb3(name: str) -> dict:
    """The saved configuration of an ``SB3:PATH`` run (``agents.sb3_agent.describe_run``).

    Raises ValueError if the path is not a saved run.
    """
    path = sb3_path(name)
    if not path:
        raise ValueError(f"agents: {name!r} needs a path after SB3: (a 'vs-gym train' run folder or its model.zip)")
    from agents import sb3_agent  # reads the run's configuration; imports neither torch nor SB3

    try:
        return dict(sb3_agent.describe_run(path))
    except ValueError as error:
        raise ValueError(f"agents: {name!r}: {error}") from None


def sb3_points(name: str) -> int | None:
    """The point count a saved policy was trained on (``describe_run``), or None for another agent."""
    if not is_sb3_spec(name):
        return None
    description = describe_sb3(name)
    return int(description["points"])


def sb3_stage_mismatch(name: str, env_options: dict) -> str | None:
    """How the stage of ``env_options`` differs from the one a saved policy was trained on (None: it can drive it)."""
    from agents.sb3_agent import stage_mismatch
    from vs_gym.stage import Stage

    stage = env_options.get("stage") or Stage()
    return stage_mismatch(describe_sb3(name), stage.lower_array, stage.upper_array)


def sb3_is_residual(name: str) -> bool:
    """Whether an ``SB3:PATH`` entry is a residual run (a policy on a classical base, ``--residual-on``)."""
    return is_sb3_spec(name) and bool(describe_sb3(name).get("residual"))


def check_agent_spec(spec: str) -> None:
    """ValueError, listing what is valid, unless ``spec`` names an agent :func:`make_agent` can build."""
    if is_sb3_spec(spec):
        describe_sb3(spec)
        return
    agents.parse_agent_spec(spec)


def check_agents_build(specs, law: str = "predictive", n_points: int = 5) -> None:
    """Build each classical agent of ``specs`` once on a small env: ValueError for a bad option value.

    A spec can name valid options with invalid values (``RLS(forgetting_factor=2)``) or an
    agent a law cannot serve; checked here, before any run, rather than in a worker mid-way.
    Saved policies are described instead (:func:`describe_sb3`), not loaded.
    """
    classical = [spec for spec in specs if not is_sb3_spec(spec)]
    if not classical:
        return
    env = make_env(n_points, "0", n_trajectories=1)
    try:
        context = agents.AgentContext.from_env(env, seed=0, privileged=True)
        for spec in classical:
            try:
                agents.make(spec, context=context, law=law)
            except ValueError as error:
                raise ValueError(f"agents: {spec!r}: {error}") from None
    finally:
        env.close()


def _registered_factory(spec: str):
    """The registry's factory of agent ``spec``, or None for a saved policy or an unknown name."""
    if is_sb3_spec(spec):
        return None
    from agents import registry

    try:
        return registry._entry(parse_spec(spec, "agents")[0]).factory
    except (AttributeError, ValueError):
        return None


def registered_in_main(spec: str) -> bool:
    """Whether agent ``spec`` was registered from a script's ``__main__`` (unknown to worker processes)."""
    factory = _registered_factory(spec)
    if factory is None:
        return False
    target = getattr(factory, "estimator", factory)  # a registered class, or a factory function
    return getattr(target, "__module__", None) == "__main__"


def is_privileged(spec: str, law: str = "predictive") -> bool:
    """Whether an agent (with ``law``) reads ground truth: ORACLE, or a privileged law.

    Privileged agents are marked in every table and chart (``ORACLE*``).
    """
    if is_sb3_spec(spec):
        return False
    return agents.is_privileged(spec) or law_is_privileged(agent_law(spec, law))


def agent_law(spec: str, law: str = "predictive") -> str:
    """The law agent ``spec`` runs with under a comparison's ``law``: its spec's or its definition's, else ``law``.

    An agent defined with its own law (the suite's winner, ``KALMAN-RGF``: the filtered law)
    keeps it whatever the comparison's law; ``KALMAN-RGF(law=predictive)`` changes it.
    """
    if is_sb3_spec(spec):
        return law
    _, options = parse_spec(spec, "agents")
    if "law" in options:
        return str(options["law"])
    return str(agents.registry.own_agent_options(spec).get("law", law))


def law_is_privileged(law: str) -> bool:
    """Whether a control law spec reads ground truth (``feedforward``: the future references)."""
    from agents import laws

    return laws.is_privileged(law)


def make_agent(spec: str, env, law: str = "predictive", seed: int = 0, envs: slice | None = None, **options):
    """Build agent ``spec`` for ``env`` with what a real controller of this rig would know.

    Parameters
    ----------
    spec : str
        An agent spec, ``NAME`` or ``NAME(key=value,...)`` of :func:`agents.available`
        (the agent's name is the spec as written), or ``SB3:PATH`` for a saved
        Stable-Baselines3 policy (loaded with ``agents.make("SB3", path=PATH, env=env)``; a
        residual run's base, :mod:`agents.residual`, gets this run's context).
    env : gymnasium.Env
        The environment the agent will drive (wrapped or not).
    law : str
        Control-law spec of classical agents (:func:`agents.laws.make_law`): ``"predictive"``
        (paper eq. 11), ``"proportional"``, ``"filtered(window=10)"``, ...
    seed : int or sequence of int
        Seed of the run; the context's weak calibration of ``F`` and noise measurement are drawn
        from streams derived from it, so every agent of a run gets the same context. For a
        vector env, one seed per env (the batch's context holds each run's measured values).
    envs : slice, optional
        With a vector env: the envs the agent drives, one seed each, when other agents drive the
        others (:func:`run_batched_episodes`); its privileged channels give their rows only.
        Default: every env.
    **options
        Further agent options, passed to :func:`agents.make` unchanged.

    Notes
    -----
    The context is ``agents.AgentContext.from_env(env, seed=seed, privileged=..., envs=envs)``, privileged
    only for ORACLE and privileged laws: a non-privileged agent never sees the true Jacobian,
    the true ``F`` or the env's noise setting.
    """
    if is_sb3_spec(spec):
        # A residual policy's base gets the same context as the classical agents of this run.
        context = agents.AgentContext.from_env(env, seed=seed) if sb3_is_residual(spec) else None
        return agents.make("SB3", path=sb3_path(spec), env=env, context=context)
    context = agents.AgentContext.from_env(env, seed=seed, privileged=is_privileged(spec, law), envs=envs)
    own_law = "law" in agents.registry.own_agent_options(spec)
    return agents.make(spec, context=context, law=None if own_law else law, **options)


# --- the Jacobian measured ------------------------------------------------------------------
class _EstimateLog:
    """The Jacobian estimates an agent used, step by step, with their poses and move conditions.

    Read through the agent's public per-step interface (``jacobian_estimates()``, a list of
    copies, and ``move_conditions()``), except for the library's own agents
    (:class:`agents.base.ServoAgent` with its own readers), whose estimator's arrays say the same
    at less cost: the estimates in use are the estimator's ``J`` of the envs that are ``ready``
    (the J behind the action, a copy of it), and a move-set estimator's conditions are
    :func:`agents.estimators.last_moves.condition_numbers` of its ``solved_joint_steps`` and
    ``solved_counts``, copied at each step and computed once after the episode, one batched SVD
    instead of one per step (the same LAPACK call on each matrix, so the same values to the bit;
    a test checks both readings agree).

    A step's readings of every env go into one row of preallocated arrays
    (:class:`vs_gym.metrics.StepRows`) with a mask of the envs whose estimate was used; they are
    split env by env after the episode (:meth:`env_arrays`).
    """

    def __init__(self, agent, n_envs: int, capacity: int = 256):
        self.agent = agent
        self.n_envs = n_envs
        self.mode: str | None = None  # "none", "live", "estimator" (decided at the first step)
        self.conditions_mode = "live"
        #: Per step with an estimate used: "used" (the envs), "estimates" (N, m, n), "poses"
        #: (N, n), and the move conditions' readings ("conditions", or the deferred
        #: "solved_joint_steps" and "solved_counts").
        self.rows = StepRows(capacity)
        self._all_conditions: np.ndarray | None = None  # (steps, N), computed once after the episode

    def _decide(self) -> None:
        from agents.base import ServoAgent

        agent = self.agent
        if not callable(getattr(agent, "jacobian_estimates", None)):  # learned policies have no estimate
            self.mode = "none"
            return
        kind = type(agent)
        own = isinstance(agent, ServoAgent) and agent.estimator is not None
        self.mode = "estimator" if own and kind.jacobian_estimates is ServoAgent.jacobian_estimates else "live"
        if not callable(getattr(agent, "move_conditions", None)):
            self.conditions_mode = "none"
        elif self.mode == "estimator" and kind.move_conditions is ServoAgent.move_conditions:
            from agents.estimators.base import JacobianEstimator
            from agents.estimators.last_moves import LastMovesEstimator

            condition = type(agent.estimator).move_condition
            if condition is JacobianEstimator.move_condition:
                self.conditions_mode = "none"  # NaN for every env: no move set
            elif condition is LastMovesEstimator.move_condition:
                self.conditions_mode = "deferred"

    def record(self, running: np.ndarray | None, joints) -> None:
        """After a ``predict``: the estimates the envs ``running`` (mask, None: all) used, at ``joints()`` (N, n)."""
        if self.mode is None:
            self._decide()
        if self.mode == "none":
            return
        rows = self.rows
        if self.mode == "estimator":
            estimator = self.agent.estimator
            if estimator.J is None:  # no env has an estimate yet
                return
            # A row even where no env's estimate was used (exploring): one check less per step.
            used = estimator.ready if running is None else estimator.ready & running
            row = rows.add_row()
            rows.put("estimates", row, estimator.J)
        else:
            values = self.agent.jacobian_estimates()
            used = np.array([value is not None for value in values], dtype=bool)
            if running is not None:
                used &= running
            if not used.any():
                return
            indices = np.flatnonzero(used)
            estimates = np.full((self.n_envs, *np.shape(values[indices[0]])), np.nan)
            for index in indices:
                estimates[index] = values[index]
            row = rows.add_row()
            rows.put("estimates", row, estimates)
        rows.put("used", row, used, bool)
        rows.put("poses", row, joints())  # the truths at these poses come after the episode
        self._all_conditions = None
        if self.conditions_mode == "deferred":
            estimator = self.agent.estimator
            steps, counts = estimator.solved_joint_steps, estimator.solved_counts
            if steps is not None:  # else no solve yet: rows without a count are NaN
                rows.put("solved_joint_steps", row, steps)
                rows.put("solved_counts", row, counts, counts.dtype)
        elif self.conditions_mode == "live":
            rows.put("conditions", row, np.array(self.agent.move_conditions(), dtype=float))

    def env_arrays(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Env ``index``'s estimates used (k, m, n), their poses (k, n) and move conditions (k,), in step order."""
        used = self.rows.get("used")
        if used is None:
            return np.zeros((0, 0, 0)), np.zeros((0, 0)), np.zeros(0)
        mine = used[:, index]
        # C order, as the copies of jacobian_estimates() are: the error norms sum in that order.
        estimates = np.ascontiguousarray(self.rows.get("estimates")[mine, index], dtype=float)
        return estimates, self.rows.get("poses")[mine, index], self._conditions()[mine, index]

    def _conditions(self) -> np.ndarray:
        """Every recorded step's move condition of every env (steps, N); NaN where there is none."""
        if self._all_conditions is not None:
            return self._all_conditions
        rows = self.rows
        values = np.full((rows.length, self.n_envs), np.nan)
        if self.conditions_mode == "live":
            values = rows.get("conditions")
        elif self.conditions_mode == "deferred" and rows.get("solved_counts") is not None:
            from agents.estimators.last_moves import condition_numbers

            # The used rows with a solve, step by step and env by env: the order of the steps.
            counts = rows.get("solved_counts")
            solved = rows.get("used") & (counts > 0)
            if solved.any():
                values[solved] = condition_numbers(rows.get("solved_joint_steps")[solved], counts[solved])
        self._all_conditions = values
        return values


def jacobian_summary(errors: list[float], conditions: list[float]) -> dict[str, float]:
    """Median and 95th percentile of the relative Jacobian errors, median of the finite move conditions."""
    finite_conditions = [value for value in conditions if math.isfinite(value)]
    return {
        "jacobian_error_median": float(np.median(errors)) if errors else math.nan,
        "jacobian_error_p95": float(np.percentile(errors, 95)) if errors else math.nan,
        "move_condition_median": float(np.median(finite_conditions)) if finite_conditions else math.nan,
    }


def run_episode(
    env,
    agent,
    seed: int,
    on_step: Callable[[dict, dict], None] | None = None,
    runaway_feature_error_px: float = RUNAWAY_FEATURE_ERROR_PX,
) -> dict:
    """Run one episode of ``agent`` on ``env`` from ``env.reset(seed=seed)`` and score it.

    Two agents run with the same seed see the same trajectories, taught references and noise
    (the env's common random numbers), so their records are paired.

    Parameters
    ----------
    env : gymnasium.Env
        A tracking environment.
    agent : object
        Anything with SB3's ``predict(observation, state, episode_start, deterministic)``.
    seed : int
        Seed of ``env.reset``.
    on_step : callable, optional
        Called as ``on_step(observation, info)`` after the reset and after every step (for
        figures and tests).
    runaway_feature_error_px : float
        Mean centroid error (px) above which a step counts as a runaway step.

    Returns
    -------
    dict
        The indices and statistics of :func:`vs_gym.metrics.summarize` over the tracked steps
        (NaN if none was tracked): ``index_0`` (on the features before the added noise, the
        paper's reading), ``index_0_measured`` (on the measured features, the v0.1 definition),
        ``index_0_noise_free`` (:func:`vs_gym.metrics.noise_free_index_0`); the Jacobian
        measured: ``jacobian_error_median`` and ``jacobian_error_p95`` of
        ``||J_hat - J||_F / ||J||_F`` over every step after the exploration (``J_hat`` the
        estimate the agent used for the step, ``J`` the rig's true Jacobian at that pose; NaN
        for agents without an estimate, such as learned policies), ``move_condition_median``
        (median condition number of the moves the estimator used, NaN without a move set);
        plus ``completed`` (every reference was tracked), ``failures`` (1 if the run failed,
        else 0), ``failure_reason`` ("" if none: a dot left an image, a non-finite action, a
        numerical error of the agent, or runaway steps), ``steps``, ``runaway_steps``,
        ``clipped_steps``, ``predict_time_s``, ``env_time_s`` (s).

    Notes
    -----
    A non-finite action or a ``LinAlgError``/``FloatingPointError`` raised by the agent ends the
    episode as a failure; any other exception propagates (it is a bug, not a result).
    """
    unwrapped = env.unwrapped
    recorder = EpisodeRecorder(unwrapped.n_trajectories)
    started = time.perf_counter()
    observation, info = env.reset(seed=seed)
    env_time = time.perf_counter() - started
    predict_time = 0.0
    recorder.record(observation, info)
    if on_step is not None:
        on_step(observation, info)
    tally = _Tally()
    estimates = _EstimateLog(agent, 1, _expected_steps(unwrapped))

    def joints():
        return unwrapped.joints[None]

    episode_start = True
    terminated = truncated = False
    while not (terminated or truncated):
        started = time.perf_counter()
        try:
            action, _ = agent.predict(observation, episode_start=np.array([episode_start]), deterministic=True)
        except (np.linalg.LinAlgError, FloatingPointError) as error:
            tally.reasons.append(f"agent error at step {tally.steps + 1}: {type(error).__name__}: {error}")
            break
        predict_time += time.perf_counter() - started
        episode_start = False
        estimates.record(None, joints)
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if not np.isfinite(action).all():
            tally.reasons.append(f"non-finite action at step {tally.steps + 1}")
            break
        started = time.perf_counter()
        observation, _, terminated, truncated, info = env.step(action)
        env_time += time.perf_counter() - started
        recorder.record(observation, info)
        if on_step is not None:
            on_step(observation, info)
        tally.add_step(info["step_clipped"], info["feature_error"], info.get("termination_reason"))
    tally.estimates, tally.poses, tally.move_conditions = estimates.env_arrays(0)
    return tally.result(_episode_log(recorder), unwrapped, runaway_feature_error_px, predict_time, env_time)


def _expected_steps(unwrapped) -> int:
    """The steps of an episode of the env ``unwrapped`` (its task's length), to preallocate its logs."""
    return int(getattr(getattr(unwrapped, "task", None), "episode_length", 255)) + 1


def _episode_log(recorder, *index):
    """A recorder's :class:`~vs_gym.metrics.EpisodeLog` (env ``index``'s of a batch's), None without tracking steps."""
    try:
        return recorder.log(*index)
    except ValueError:  # the episode ended before tracking started
        return None


def _rows_in_memory_order(rows: np.ndarray) -> np.ndarray:
    """Each row of ``rows`` (T, ...) flattened as ``row.ravel(order="K")`` flattens it: (T, size)."""
    axes = sorted(range(1, rows.ndim), key=lambda axis: -abs(rows.strides[axis]))
    return np.transpose(rows, (0, *axes)).reshape(len(rows), -1)


class _Tally:
    """What one episode counts as it goes (the one scoring of a run, single or in a batch)."""

    def __init__(self):
        self.reasons: list[str] = []
        # The estimates used (k, m, n), the joints (mm, deg, deg) they were used at (k, n) and
        # their move conditions (k,), from an _EstimateLog; the true Jacobians at those poses
        # are computed once, after the episode (jacobian_errors): one batched call.
        self.estimates = np.zeros((0, 0, 0))
        self.poses = np.zeros((0, 0))
        self.move_conditions = np.zeros(0)
        self.steps = self.runaway_steps = self.clipped_steps = 0
        self.feature_errors: list[float] = []

    def jacobian_errors(self, rig) -> list[float]:
        """``||J_hat - J||_F / ||J||_F`` of every estimate, ``J`` the rig's true Jacobian at its pose.

        ``rig.jacobian_many`` gives each row exactly ``rig.jacobian`` of that pose, and each
        norm is the ``dot`` of the row flattened in its memory order, as ``np.linalg.norm``
        takes it of one step's arrays (``ravel(order="K")``; another order rounds differently),
        so the errors are bit for bit those of a per-step ``norm(estimate - truth) / norm(truth)``.
        """
        if not len(self.estimates):
            return []
        truths = rig.jacobian_many(self.poses)
        differences = _rows_in_memory_order(self.estimates - truths)
        truths = _rows_in_memory_order(truths)
        errors = np.sqrt(np.vecdot(differences, differences)) / np.sqrt(np.vecdot(truths, truths))
        return errors.tolist()

    def add_step(self, clipped, feature_error, termination_reason) -> None:
        """One env step: whether it was clipped, its mean centroid error (px), why the episode ended."""
        self.steps += 1
        self.clipped_steps += bool(clipped)
        self.feature_errors.append(float(feature_error))
        if termination_reason is not None:
            self.reasons.append(f"{termination_reason} at step {self.steps}")

    def result(self, log, unwrapped, runaway_feature_error_px: float, predict_time: float, env_time: float):
        """The record of the episode (see :func:`run_episode`) of tracking steps ``log`` (None: it had none)."""
        reasons = list(self.reasons)
        runaway_steps = sum(error > runaway_feature_error_px for error in self.feature_errors)
        if runaway_steps:
            steps_text = "1 step" if runaway_steps == 1 else f"{runaway_steps} steps"
            reasons.append(f"runaway: mean centroid error above {runaway_feature_error_px:g} px in {steps_text}")
        if log is not None:
            scores = {**summarize(log), "index_0_noise_free": noise_free_index_0(unwrapped.rig, log)}
        else:  # the episode ended before tracking started
            scores = {"index_0": math.nan, "index_0_measured": math.nan, "index_1": math.nan, "index_2": math.nan}
            scores["tracking_steps"] = 0
            scores["index_0_noise_free"] = math.nan
        completed = scores["tracking_steps"] == unwrapped.n_trajectories * unwrapped.points_per_trajectory
        return {
            **scores,
            **jacobian_summary(self.jacobian_errors(unwrapped.rig), self.move_conditions.tolist()),
            "completed": bool(completed),
            "failures": int(bool(reasons)),
            "failure_reason": "; ".join(reasons),
            "steps": self.steps,
            "runaway_steps": int(runaway_steps),
            "clipped_steps": int(self.clipped_steps),
            "predict_time_s": predict_time,
            "env_time_s": env_time,
        }


# --- batched episodes: every seed of a cell at once -------------------------------------------
#: Context fields that are the same for every seed of a cell (the others, the weak calibration
#: and the noise measured at rest, are drawn from each run's seed).
SEED_FREE_CONTEXT_FIELDS = frozenset({"joint_step_limit", "n_features", "jacobian_source", "reference_source"})


class BatchFailed(RuntimeError):
    """A batched agent raised a numerical error: which of its envs caused it is not known (rerun them singly).

    ``records`` holds the batched episode's records, None for every env of an agent that
    raised: the envs of the other agents of the batch ran on to their end.
    """

    def __init__(self, message: str, records: list[dict | None] | None = None):
        super().__init__(message)
        self.records = records


def vector_env_available() -> bool:
    """Whether :data:`ENV_ID` has a native vector env (``gym.make_vec`` with ``vector_entry_point``)."""
    spec = gym.spec(ENV_ID)
    return bool(getattr(spec, "vector_entry_point", None))


def batched_agents_available() -> bool:
    """Whether the classical agents step a batch of envs as arrays (``agents.batch``)."""
    import importlib.util

    return importlib.util.find_spec("agents.batch") is not None


def supports_batch(spec: str, law: str = "predictive") -> bool:
    """Whether agent ``spec`` can run many runs (seeds, noise levels) as one batched episode, as they run alone.

    True for a classical agent of the registry whose estimator takes from the context only
    fields that are the same for every seed (:data:`SEED_FREE_CONTEXT_FIELDS`: the step
    limit, the feature count, the privileged channels) or fields it takes one per env
    (``per_env_parameters`` of its class: KALMAN's measured noise, FUNDMAT's calibrated ``F``),
    when the native vector env and batched agents are installed. The batch's context then
    holds each seed's measured values (``AgentContext.from_env(vector_env, seed=seeds)``).
    False for saved policies and for factories of unknown needs (a user's plain function).
    """
    if not (vector_env_available() and batched_agents_available()):
        return False
    from agents import registry

    factory = _registered_factory(spec)
    if factory is None:
        return False
    fields = getattr(factory, "from_context", None)
    if not isinstance(factory, registry.EstimatorFactory) or fields is None:
        return False
    per_env = set(getattr(factory.estimator, "per_env_parameters", ()))
    return all(field in SEED_FREE_CONTEXT_FIELDS or parameter in per_env for parameter, field in fields.items())


def make_vector_env(
    seeds: int,
    n_points: int = 5,
    noise="0",
    feature_mode: str = "projected",
    n_trajectories: int = 50,
    teach_noise: bool = False,
    **env_options,
):
    """The native vector env of ``seeds`` runs (``gym.make_vec`` of :data:`ENV_ID`).

    Env ``i`` reset with seed ``s_i`` runs exactly the single env of :func:`make_env` reset
    with ``s_i``; the arguments are :func:`make_env`'s, except that ``noise`` may also be a
    list of ``seeds`` noise specs, one per env (each env is then the single env of its own).
    """
    return gym.make_vec(
        ENV_ID,
        num_envs=seeds,
        vectorization_mode="vector_entry_point",
        n_points=n_points,
        noise_model=noise,
        teach_noise=teach_noise,
        feature_mode=feature_mode,
        n_trajectories=n_trajectories,
        **env_options,
    )


class _Driver:
    """One batched agent of a batched episode, the envs it drives (a slice of the vector env's) and what it used."""

    def __init__(self, agent, envs: slice, running: np.ndarray, capacity: int, env):
        self.agent, self.envs, self.env = agent, envs, env
        self.running = running[envs]  # a view of the episode's mask: its envs still counted
        self.count = len(self.running)
        self.every_env = self.count == len(running)
        self.n_running = self.count
        self.action_shape = (self.count, *env.single_action_space.shape)
        self.estimates = _EstimateLog(agent, self.count, capacity)
        self.predict_time = np.zeros(self.count)
        self.shared_predict = 0.0  # the predict time since its running envs last changed, per running env
        self.error: BaseException | None = None  # the numerical error it raised, if it did

    def joints(self) -> np.ndarray:
        """Its envs' joint positions (n, 3) (the vector env's, read at the call)."""
        joints = self.env.joints
        return joints if self.every_env else joints[self.envs]

    def settle(self) -> None:
        """Give the predict time so far to the running envs, before they change."""
        self.predict_time[self.running] += self.shared_predict
        self.shared_predict = 0.0


def _drivers(agent, env, running: np.ndarray, capacity: int) -> list[_Driver]:
    """The drivers of :func:`run_batched_episodes`'s ``agent``: one agent of every env, or (agent, slice) pairs."""
    count = len(running)
    if not isinstance(agent, (list, tuple)):
        return [_Driver(agent, slice(0, count), running, capacity, env)]
    drivers = [_Driver(each, envs, running, capacity, env) for each, envs in agent]
    covered = [index for driver in drivers for index in range(count)[driver.envs]]
    if covered != list(range(count)):
        raise ValueError(f"the agents' slices must cover the {count} envs once, in order; got {covered}")
    return drivers


def run_batched_episodes(
    env,
    agent,
    seeds,
    on_step: Callable[[int, dict, dict], None] | None = None,
    runaway_feature_error_px: float = RUNAWAY_FEATURE_ERROR_PX,
    on_log: Callable[[int, EpisodeLog | None], None] | None = None,
) -> list[dict]:
    """Run one episode per seed at once, env ``i`` of the vector ``env`` from ``seeds[i]``, with batched agents.

    Each env's record is the one :func:`run_episode` gives for its seed on a single env: env
    ``i`` of the native vector env reset with ``seeds[i]`` follows the single env reset with it,
    and a batched agent acts on each env as a single agent would. An env whose episode ends (a
    dot left an image, the last reference, a non-finite action) stops counting there, with the
    single path's failure reason; the others go on. The vector env then autoresets it and it
    gets null actions until every env is done: nothing of it is counted any more.

    Several agents can share the vector env, each driving its own envs (a slice): each is
    given its envs' rows of every observation, as if it drove a vector env of its own, and is
    no longer asked once all of them have ended. They then share the cost of the env's steps.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        A native vector env of :func:`make_vector_env` with ``len(seeds)`` envs.
    agent : agents.base.ClassicalAgent or list of (agent, slice)
        A batched agent built for ``env`` (:func:`make_agent` with the vector env), or agents
        each with the slice of the envs it drives (consecutive, covering every env once; its
        context of those envs: :func:`make_agent` with ``envs``).
    seeds : sequence of int
        One seed per env.
    on_step : callable, optional
        Called as ``on_step(env_index, observation, info)`` with the batched observation and
        info, after the reset and after every step that env ``env_index`` still counts.
    runaway_feature_error_px : float
        Mean centroid error (px) above which a step counts as a runaway step.
    on_log : callable, optional
        Called once per env after the episode, as ``on_log(env_index, log)`` with its
        :class:`~vs_gym.metrics.EpisodeLog` (the joints and reference joints of every tracking
        step it counted, among others), or None if it counted none: its joint-space path, read
        from what the episode recorded anyway (cheaper than an ``on_step`` at every step).

    Returns
    -------
    list of dict
        Per seed, the record of :func:`run_episode`; ``predict_time_s`` and ``env_time_s`` are
        the batch's times shared evenly among the envs still running.

    Raises
    ------
    BatchFailed
        If an agent raised ``LinAlgError`` or ``FloatingPointError`` (a single run of each of
        its seeds then tells which runs fail, and how); after the episode, with the records of
        the other agents' envs (its ``records``).
    """
    seeds = [int(seed) for seed in seeds]
    count = len(seeds)
    single = env.env.unwrapped  # the vector env's single env: its rig, trajectories, references
    capacity = _expected_steps(single)
    running = np.ones(count, dtype=bool)
    drivers = _drivers(agent, env, running, capacity)
    recorder = BatchEpisodeRecorder(count, single.n_trajectories, capacity=capacity)
    # Every step's clipped flags and mean centroid errors, batch-wide: an env's counted steps are
    # the first ones (it stops counting for good), so they are split env by env at the end.
    counts = StepRows(capacity)
    reasons: list[list[str]] = [[] for _ in range(count)]
    steps = np.zeros(count, dtype=np.int64)  # per env, the steps it counted (set when it stops)
    env_time = np.zeros(count)
    shared_env = 0.0  # the env time since the running envs last changed, per running env
    started = time.perf_counter()
    observation, info = env.reset(seed=seeds)
    env_time += (time.perf_counter() - started) / count
    n_running, step = count, 0
    counted = None  # the mask of the envs still counted, None while it is every env (no masks to apply)
    recorder.record(observation, info)
    if on_step is not None:
        for index in range(count):
            on_step(index, observation, info)

    def stop(envs: np.ndarray) -> None:
        """The envs ``envs`` (mask, running) stop counting after ``step`` steps; their times so far are theirs."""
        nonlocal shared_env, n_running, counted
        env_time[running] += shared_env
        shared_env = 0.0
        for driver in drivers:
            driver.settle()
        running[envs] = False
        steps[envs] = step
        n_running, counted = int(running.sum()), running
        for driver in drivers:
            driver.n_running = int(driver.running.sum())

    episode_start, not_starting = np.ones(count, dtype=bool), np.zeros(count, dtype=bool)
    while n_running:
        if len(drivers) == 1:
            actions = _predict(drivers[0], observation, episode_start, counted)
        else:
            actions = np.zeros((count, *env.single_action_space.shape))
            for driver in drivers:
                if driver.n_running:  # an agent whose envs have all ended is not asked any more
                    envs = driver.envs
                    own = {key: value[envs] for key, value in observation.items()}
                    actions[envs] = _predict(driver, own, episode_start[envs], counted)
        failed = [driver for driver in drivers if driver.error is not None and driver.n_running]
        if failed:  # an agent raised: its envs stop counting (their records are not known)
            stopping = np.zeros(count, dtype=bool)
            for driver in failed:
                stopping[driver.envs] = driver.running
            stop(stopping)
            if not n_running:
                break
        episode_start = not_starting
        if not np.isfinite(actions).all():
            failed = running & ~np.isfinite(actions).all(axis=1)
            for index in np.flatnonzero(failed):
                reasons[index].append(f"non-finite action at step {step + 1}")
            if failed.any():
                stop(failed)
                if not n_running:
                    break
        if counted is not None:
            actions[~running] = 0.0  # ends that are no longer counted: any valid action
        started = time.perf_counter()
        observation, _, terminated, truncated, info = env.step(actions)
        shared_env += (time.perf_counter() - started) / n_running
        step += 1
        row = counts.add_row()
        counts.put("clipped", row, info["step_clipped"], bool)
        counts.put("feature_error", row, info["feature_error"])
        recorder.record(observation, info, counted)
        if on_step is not None:
            for index in np.flatnonzero(running):
                on_step(index, observation, info)
        has_reason = info.get("_termination_reason")
        if has_reason is not None:
            for index in np.flatnonzero(running & has_reason):
                reasons[index].append(f"{info['termination_reason'][index]} at step {step}")
        ended = np.logical_or(terminated, truncated)
        if ended.any():
            ended &= running
            if ended.any():
                stop(ended)
    records: list[dict | None] = []
    for driver in drivers:
        for position, index in enumerate(range(count)[driver.envs]):
            if driver.error is not None:
                records.append(None)
                continue
            tally = _Tally()
            tally.reasons = reasons[index]
            tally.steps = int(steps[index])
            if tally.steps:
                tally.clipped_steps = int(counts.get("clipped")[: tally.steps, index].sum())
                tally.feature_errors = counts.get("feature_error")[: tally.steps, index].tolist()
            tally.estimates, tally.poses, tally.move_conditions = driver.estimates.env_arrays(position)
            log = _episode_log(recorder, index)
            if on_log is not None:
                on_log(index, log)
            predict, stepping = float(driver.predict_time[position]), float(env_time[index])
            records.append(tally.result(log, single, runaway_feature_error_px, predict, stepping))
    errors = [driver.error for driver in drivers if driver.error is not None]
    if errors:
        raise BatchFailed(f"{type(errors[0]).__name__}: {errors[0]}", records) from errors[0]
    return records


def _predict(driver: _Driver, observation: dict, episode_start: np.ndarray, counted) -> np.ndarray:
    """The actions (n, a) of a driver's agent for its envs' ``observation``, its estimates used recorded.

    A numerical error of the agent (``LinAlgError``, ``FloatingPointError``) is kept as the
    driver's ``error`` (its actions then null) for :func:`run_batched_episodes` to stop its envs.
    """
    started = time.perf_counter()
    try:
        actions, _ = driver.agent.predict(observation, episode_start=episode_start, deterministic=True)
    except (np.linalg.LinAlgError, FloatingPointError) as error:
        driver.error = error
        return np.zeros(driver.action_shape)
    driver.shared_predict += (time.perf_counter() - started) / driver.n_running
    driver.estimates.record(None if counted is None else driver.running, driver.joints)
    return np.array(actions, dtype=np.float64).reshape(driver.count, -1)


def check_law(law: str) -> str:
    """``law`` if it is a control-law spec (``"predictive"``, ``"filtered(window=5)"``), else ValueError.

    The message lists the laws and their options (:mod:`agents.laws`).
    """
    from agents import laws

    name, options = parse_spec(law, "law")
    laws.is_privileged(name)  # an unknown name: the laws' own message, listing them
    valid = ["gain", *laws.law_options(name)]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ValueError(f"law: unknown option(s) {unknown} for {name!r}; valid: {', '.join(valid)}")
    return law
