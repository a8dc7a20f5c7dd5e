"""The three contact-rich tasks and their registered env classes."""

from fdvla_gym.envs.tasks.press_button import PressButtonEnv

__all__ = ["PressButtonEnv"]
