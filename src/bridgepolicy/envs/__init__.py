"""Simulated environments. Importing this package picks the headless GL backend (EGL, else OSMesa)
before MuJoCo is first imported, since MuJoCo reads MUJOCO_GL once, at import."""

from bridgepolicy.envs.rendering import select_backend

select_backend()
