"""vlapro-envs: Meta-World task families with ground-truth procedural states, as Gymnasium envs.

``import vlapro_envs`` registers every ``VLAPro/...`` id (installing the package also registers
them the first time ``gymnasium`` is imported). The catalog API is light: no MuJoCo is loaded
until an env is made.

Example:
    >>> import vlapro_envs
    >>> vlapro_envs.get_task("pick-place").procedural_states[0].action
    'pick'
"""

import os

# MuJoCo picks its OpenGL backend when `mujoco` is first imported; headless EGL is the working
# default here (see vlapro_envs/rendering.py). An explicit MUJOCO_GL is respected.
os.environ.setdefault("MUJOCO_GL", "egl")

from .catalog import SPLITS, TaskSpec, get_task, list_families, list_tasks
from .registration import register_envs

__all__ = ["SPLITS", "TaskSpec", "get_task", "list_families", "list_tasks", "register_envs"]
__version__ = "0.1.0"

register_envs()
