"""vs-gym's controllers: image-Jacobian estimators and control laws behind one agent interface.

>>> import agents
>>> "RLS" in agents.available()
True
"""

from agents.base import Agent, ServoAgent
from agents.registry import available, estimator_options, make, register

__all__ = ["Agent", "ServoAgent", "available", "estimator_options", "make", "register"]
