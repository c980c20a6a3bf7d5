"""Gymnasium wrappers: VLA-Pro's per-chunk procedural memory, BehaviorVLA's phase prior, the instruction's embedding,
a state whose positions are read from the frame. This folder installs as ``vlapro_envs.wrappers``.

Wrappers import :mod:`vlapro_envs.policies` and :mod:`vlapro_envs.memory` and read the suite only through ``info``
(``task``, ``instruction``, ``stage``, ``procedural_state``, ``success``), so they wrap any env
that keeps that contract. ``import vlapro_envs.wrappers`` loads Gymnasium, numpy and the torch-free parts of
:mod:`vlapro_envs.policies`; torch loads when a wrapper is given a module or a model.
"""

from vlapro_envs.errors import check_import_name

check_import_name(__name__, "wrappers")  # `import wrappers` from the repository root is refused

from .errors import InfoContractError, SpaceMismatchError, WrapperArgumentError, WrapperError
from .instruction import InstructionEmbeddingWrapper
from .memory import ProceduralMemoryWrapper, retrieve_memories
from .perceived_state import PerceivedStateWrapper
from .phase_prior import PhasePriorWrapper

__all__ = ["ProceduralMemoryWrapper", "PhasePriorWrapper", "PerceivedStateWrapper", "InstructionEmbeddingWrapper", "retrieve_memories",
           "WrapperError", "WrapperArgumentError", "SpaceMismatchError", "InfoContractError"]
