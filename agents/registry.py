"""Agents by name: the paper's names for its estimators, plus ORACLE."""

from __future__ import annotations

import inspect
from collections.abc import Callable

from agents.base import Agent, ServoAgent
from agents.estimators import (
    BroydenEstimator,
    FundamentalMatrixEstimator,
    KalmanEstimator,
    LastMovesEstimator,
    OracleJacobian,
    RLSEstimator,
)
from agents.estimators.base import JacobianEstimator

#: Name -> estimator class (or factory) and the fixed options that make the paper's variant,
#: in the paper's order (section 3.3), then ORACLE.
_ESTIMATORS: dict[str, tuple[Callable[..., JacobianEstimator], dict]] = {
    "3LAST": (LastMovesEstimator, {"n_moves": 3, "selection": "last", "among_last": None, "weighting": "none"}),
    "3+REL": (LastMovesEstimator, {"n_moves": 3, "selection": "reliable", "among_last": 10, "weighting": "none"}),
    "10LASTW": (
        LastMovesEstimator,
        {"n_moves": 10, "selection": "last", "among_last": None, "weighting": "reliability"},
    ),
    "10+REL": (LastMovesEstimator, {"n_moves": 10, "selection": "reliable", "among_last": None, "weighting": "none"}),
    "FUNDMAT": (FundamentalMatrixEstimator, {"n_moves": 10, "among_last": None}),
    "BROYDEN": (BroydenEstimator, {}),
    "RLS": (RLSEstimator, {}),
    "KALMAN": (KalmanEstimator, {}),
    "ORACLE": (OracleJacobian, {}),
}

#: Options every classical agent takes, whatever its estimator.
AGENT_OPTIONS = ("joint_step_limit", "law", "gain", "exploration_fraction")


def register(name: str, estimator: Callable[..., JacobianEstimator], **fixed_options) -> None:
    """Make an estimator available to :func:`make` under ``name``.

    ``fixed_options`` are passed to ``estimator`` every time (for example the window size
    that makes 3LAST out of the last-moves estimator); a user cannot override them.
    """
    _ESTIMATORS[name] = (estimator, fixed_options)


def available() -> list[str]:
    """Names :func:`make` knows, in registration order (the paper's order, then ORACLE)."""
    names = [name for name in _ESTIMATORS if name != "ORACLE"]
    return names + ["ORACLE"]


def estimator_options(name: str) -> list[str]:
    """The options the estimator of agent ``name`` accepts."""
    estimator, fixed = _lookup(name)
    parameters = inspect.signature(estimator).parameters
    return [option for option in parameters if option not in fixed and option != "self"]


def _load_sb3(path):
    from agents.sb3_agent import SB3Agent  # needs the rl extra: imported only when asked for

    return SB3Agent.load(path)


#: Learned agents: not an estimator plus a law, but a saved policy. Name -> loader(**options).
#: Kept out of :func:`available` because each needs a path to a saved run.
_LEARNED: dict[str, Callable] = {"SB3": _load_sb3}


def make(
    name: str,
    joint_step_limit=None,
    law: str = "predictive",
    gain: float = 1.0,
    exploration_fraction: float = 0.25,
    **options,
) -> Agent:
    """Build the agent called ``name``.

    Parameters
    ----------
    name : str
        One of :func:`available`: ``3LAST``, ``3+REL``, ``10LASTW``, ``10+REL``, ``FUNDMAT``,
        ``BROYDEN``, ``RLS``, ``KALMAN``, ``ORACLE``; or ``SB3`` with ``path=`` a run saved by
        ``vs-gym train`` (its directory or its ``model.zip``; needs the ``rl`` extra).
    joint_step_limit : array_like
        The environment's per-period joint step limit ``(mm, deg, deg)``
        (``env.unwrapped.joint_step_limit``). Required by every classical agent; a saved
        policy carries its own action scaling.
    law, gain, exploration_fraction
        See :class:`agents.base.ServoAgent`.
    **options
        Options of the estimator (``estimator_options(name)`` lists them), for example
        ``forgetting_factor`` for RLS, ``fundamental_matrix`` for FUNDMAT, ``jacobian_source``
        for ORACLE.

    Raises
    ------
    ValueError
        For an unknown name or option, listing the valid ones.
    """
    if name in _LEARNED:
        if set(options) != {"path"}:
            raise ValueError(f"agent {name!r} takes exactly one option, path=..., got {sorted(options)}")
        return _LEARNED[name](options["path"])
    if joint_step_limit is None:
        raise ValueError(f"agent {name!r} needs joint_step_limit (env.unwrapped.joint_step_limit, mm and deg)")
    estimator, fixed = _lookup(name)
    valid = estimator_options(name)
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for agent {name!r}; valid: {sorted(valid) + list(AGENT_OPTIONS)}"
        )
    return ServoAgent(
        estimator(**fixed, **options),
        joint_step_limit,
        law=law,
        gain=gain,
        exploration_fraction=exploration_fraction,
        name=name,
    )


def _lookup(name: str):
    if name not in _ESTIMATORS:
        raise ValueError(f"unknown agent {name!r}; valid names: {available() + list(_LEARNED)}")
    return _ESTIMATORS[name]
