"""Deploy targets behind one :class:`~fdvla_gym.deploy.robots.base.Robot` interface."""

from fdvla_gym.deploy.robots.base import ActionScale, Robot, validate_action

__all__ = ["ActionScale", "Robot", "validate_action"]
