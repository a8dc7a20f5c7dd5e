"""The three contact-rich tasks and their registered env classes."""

from fdvla_gym.envs.tasks.clean_whiteboard import CleanWhiteboardEnv
from fdvla_gym.envs.tasks.insert_plug import InsertPlugEnv
from fdvla_gym.envs.tasks.press_button import PressButtonEnv

__all__ = ["CleanWhiteboardEnv", "InsertPlugEnv", "PressButtonEnv"]
