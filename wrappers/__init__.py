"""Gymnasium wrappers: VLA-Pro's per-chunk procedural memory, BehaviorVLA's phase prior, the instruction's embedding,
a state whose positions are read from the frame.

Wrappers import :mod:`policies` and :mod:`memory` and read the suite only through ``info``
(``task``, ``instruction``, ``stage``, ``procedural_state``, ``success``), so they wrap any env
that keeps that contract. ``import wrappers`` loads Gymnasium, numpy and the torch-free parts of
:mod:`policies`; torch loads when a wrapper is given a module or a model.
"""

from .instruction import InstructionEmbeddingWrapper
from .memory import ProceduralMemoryWrapper, retrieve_memories
from .perceived_state import PerceivedStateWrapper
from .phase_prior import PhasePriorWrapper

__all__ = ["ProceduralMemoryWrapper", "PhasePriorWrapper", "PerceivedStateWrapper", "InstructionEmbeddingWrapper", "retrieve_memories"]
