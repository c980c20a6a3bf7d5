"""The LeRobot bridge: LeRobot's evaluation, datasets and policies on the suite.

* :mod:`.envconfig`: the ``vlapro`` env type of ``lerobot-eval`` / ``lerobot-train``
  (``--env.discover_packages_path=vlapro_envs.experiments.lerobot_bridge --env.type=vlapro``),
  defined when LeRobot imports;
* :mod:`.observations`: a suite env in LeRobot's observation, info and feature conventions;
* :mod:`.names`: what ``--env.task`` names (tasks, families, splits, tracks, task sets);
* :mod:`.dataset`: our demonstrations as a LeRobotDataset (``vlapro demos --format lerobot``),
  the stage and procedural-state codes as extra features;
* :mod:`.policy`: a LeRobot ``PreTrainedPolicy`` (ACT, Diffusion...) as a method of the rollout
  engine (``Method("lerobot")``), fed the observation its ``input_features`` name, batched,
  optionally under procedural memory;
* :mod:`.bank`: that memory for a LeRobot policy, one peft LoRA per seen task trained with the
  policy's own loss on an exported dataset, and the task's procedural states from its codes;
* :mod:`.prior`: BehaviorVLA's phase prior (``PhasePriorWrapper``) as a LeRobot policy's input,
  appended to ``observation.state`` in the export (``--phase-prior``) and in the engine alike.

An export and the engine agree by construction: ``--state`` (``none``, ``agent_pos``: the default
with frames, ``full``: the default without) picks the dataset's state features, each export maps
to one observation type, and frames are never paired with the full simulator state, so a policy
trained on pixels reads nothing privileged at inference (LeRobot's Meta-World setup).

Everything except the LeRobot calls themselves is plain code that imports without LeRobot
(LeRobot 0.6.1 needs Python >= 3.12 and torch < 2.12: a venv of its own, ``tools/lerobot_lane.sh``).
"""

from __future__ import annotations

from . import envconfig  # registers --env.type=vlapro when LeRobot imports
from .names import TaskSpecError, resolve_task_groups
from .observations import OBS_TYPES, LeRobotObservation, PolicyFeaturesError, observation_features, policy_observation

__all__ = ["OBS_TYPES", "LeRobotObservation", "observation_features", "policy_observation", "PolicyFeaturesError",
           "resolve_task_groups", "TaskSpecError", "lerobot_available"]

def lerobot_available() -> bool:
    """Whether LeRobot imports here (the ``vlapro`` env type is then registered)."""
    return envconfig.VLAProEnvConfig is not None
