"""vs-gym's controllers: image-Jacobian estimators and control laws behind one agent interface.

An agent is composed of three pieces: the initial exploration (:class:`agents.base.Exploration`),
an estimator (:mod:`agents.estimators`, fed one :class:`agents.estimators.Move` at a time; its
state is visible as attributes, filterpy style) and a control law (:mod:`agents.laws`). A new
estimator is one :class:`agents.estimators.JacobianEstimator` subclass plus
``agents.register("NAME", MyEstimator)``.

>>> import agents
>>> agents.available()
['3LAST', '3+REL', '10LASTW', '10+REL', 'FUNDMAT', 'BROYDEN', 'RLS', 'KALMAN', 'ORACLE']
>>> agent = agents.make("RLS", joint_step_limit=[6.0, 3.0, 4.0], forgetting_factor=0.9)
"""

from agents.base import Agent, ServoAgent
from agents.history import MoveHistory
from agents.registry import available, estimator_options, make, register

__all__ = ["Agent", "MoveHistory", "ServoAgent", "available", "estimator_options", "make", "register"]
