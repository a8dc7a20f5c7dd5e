"""fdvla-gym: contact-rich PyBullet Gymnasium environments with a wrist F/T sensor, and FD-VLA agents.

Importing the package registers the environment ids listed in :data:`ENV_IDS`.
"""

from fdvla_gym.envs.registration import ENV_IDS, register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["ENV_IDS", "__version__"]
