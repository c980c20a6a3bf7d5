"""The experiments on top of the suite: demonstrations, VLA-Pro and BehaviorVLA runs, the one rollout engine.

The top floor: it may import everything (``vlapro_envs.memory``, ``.policies``, ``.wrappers`` and
the suite); nothing of the suite imports it. Needs the ``[eval]`` extra (``[ray]`` for the Ray
backend). :mod:`.engine` runs every experiment's episodes; :mod:`.stats` and :mod:`.report`
turn its records into the tables and figures in ``docs/``.
"""

from vlapro_envs.errors import check_import_name

check_import_name(__name__, "experiments")  # `import experiments` from the repository root is refused

