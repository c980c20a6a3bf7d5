"""vlapro-envs: Meta-World task families with ground-truth procedural states, as Gymnasium envs.

``import vlapro_envs`` registers every ``VLAPro/...`` id (installing the package also registers
them the first time ``gymnasium`` is imported). The catalog API is light: no MuJoCo is loaded
until an env is made.

Example:
    >>> import vlapro_envs
    >>> vlapro_envs.get_task("pick-place").procedural_states[0].action
    'pick'
"""

# Importing changes no environment variable: the renderer picks its OpenGL backend at the first
# frame (MUJOCO_GL if set, else headless EGL where no display exists; see vlapro_envs/rendering.py).
from .catalog import SPLITS, TaskSpec, get_task, list_families, list_tasks
from .registration import register_envs

__all__ = ["SPLITS", "TaskSpec", "get_task", "list_families", "list_tasks", "register_envs"]
__version__ = "0.1.0"

register_envs()
