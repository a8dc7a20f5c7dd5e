"""Simulator side: PyBullet sim wrapper, UR5e robot, sensors, tasks and the Gymnasium env."""
