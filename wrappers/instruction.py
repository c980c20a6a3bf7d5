"""The instruction's embedding in the observation, computed once per episode at reset."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.core import ActType, ObsType
from gymnasium.error import ResetNeeded

from vlapro_envs.memory.errors import EmbeddingError

from .errors import InfoContractError, SpaceMismatchError, WrapperArgumentError

__all__ = ["InstructionEmbeddingWrapper"]


class InstructionEmbeddingWrapper(gym.ObservationWrapper[Any, ActType, ObsType], gym.utils.RecordConstructorArgs):
    """Appends the unit-length embedding of ``info["instruction"]`` to every observation.

    A policy that must know which task it is doing (an SB3 ``MlpPolicy`` trained on a task
    family, a base policy conditioned on the language instruction ``l`` of VLA-Pro sec. 3.2)
    sees it here. The embedding is computed at ``reset`` from the episode's instruction (cached
    per text) and is constant for the episode.

    Args:
        env: an env with ``info["instruction"]`` at reset (the suite's info contract).
        embedder: any :class:`vlapro_envs.memory.Embedder` (``list[str] -> (n, d)`` with an ``id``), e.g.
            :class:`vlapro_envs.memory.MiniLMEmbedder`; vectors are checked and normalised by
            :func:`vlapro_envs.memory.embedders.embed_texts`.
        flatten: ``False``: a Dict observation ``{"state": obs, "instruction": (d,)}`` (or the
            wrapped Dict's keys plus ``"instruction"``), for SB3's ``MultiInputPolicy``;
            ``True``: one flat Box, ``concat(obs, embedding)``, for ``MlpPolicy`` (needs a 1-D Box).
        dim: the embedding's size; ``None`` embeds one probe text at construction to learn it.

    Only ``flatten`` and ``dim`` are recorded for ``env.spec``: the embedder is a live model.

    Example:
        >>> import gymnasium as gym
        >>> from vlapro_envs.memory import FunctionEmbedder
        >>> emb = FunctionEmbedder(lambda texts: [[len(t), 1.0] for t in texts], id="length")
        >>> env = InstructionEmbeddingWrapper(gym.make("VLAPro/reach-v0"), emb, flatten=True)
        >>> env.observation_space.shape
        (41,)
        >>> obs, info = env.reset(seed=0)
        >>> bool(abs(np.linalg.norm(obs[39:]) - 1) < 1e-6)
        True
        >>> env.close()
    """

    def __init__(self, env: gym.Env[ObsType, ActType], embedder: Any, *, flatten: bool = False, dim: int | None = None) -> None:
        from vlapro_envs.memory.embedders import embed_texts

        if not (callable(embedder) and isinstance(getattr(embedder, "id", None), str)):
            raise WrapperArgumentError(f"embedder must be callable as embedder(list[str]) -> (n, d) with a string `id`, got {embedder!r}")
        if not isinstance(flatten, bool):
            raise WrapperArgumentError(f"flatten must be a bool, got {flatten!r}")
        if dim is None:
            dim = int(embed_texts(embedder, ["instruction"]).shape[1])
        elif isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
            raise WrapperArgumentError(f"dim must be an int >= 1 or None, got {dim!r}")
        gym.utils.RecordConstructorArgs.__init__(self, flatten=flatten, dim=dim)
        gym.ObservationWrapper.__init__(self, env)

        inner = env.observation_space
        emb_space = spaces.Box(-1.0, 1.0, (int(dim),), dtype=np.float32)
        if flatten:
            if not isinstance(inner, spaces.Box) or len(inner.shape) != 1:
                raise SpaceMismatchError(f"flatten=True needs a 1-D Box observation space, got {inner}")
            dtype = np.result_type(inner.dtype, np.float32)
            self.observation_space = spaces.Box(
                np.concatenate([inner.low, emb_space.low]).astype(dtype),
                np.concatenate([inner.high, emb_space.high]).astype(dtype),
                dtype=dtype,
            )
        elif isinstance(inner, spaces.Dict):
            if "instruction" in inner.spaces:
                raise SpaceMismatchError(f"the observation Dict already has an 'instruction' key: {inner}")
            self.observation_space = spaces.Dict({**inner.spaces, "instruction": emb_space})
        else:
            self.observation_space = spaces.Dict({"state": inner, "instruction": emb_space})

        self.embedder = embedder
        self.flatten = flatten
        self.dim = int(dim)
        self._embed = embed_texts
        self._cache: dict[str, np.ndarray] = {}
        self._current: np.ndarray | None = None

    def embedding(self, instruction: str) -> np.ndarray:
        """The (cached) unit float32 embedding of ``instruction``, shape ``(dim,)``."""
        vec = self._cache.get(instruction)
        if vec is None:
            vec = self._embed(self.embedder, [instruction])[0]
            if vec.shape != (self.dim,):
                raise EmbeddingError(f"embedder {self.embedder.id!r} gave dimension {vec.shape[0]}, this wrapper has dim={self.dim}")
            vec.setflags(write=False)
            self._cache[instruction] = vec
        return vec

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env and embed the episode's instruction."""
        obs, info = self.env.reset(seed=seed, options=options)
        if "instruction" not in info:
            raise InfoContractError(f"InstructionEmbeddingWrapper needs info['instruction'] at reset; this env's info has {sorted(info)}")
        self._current = self.embedding(info["instruction"])
        return self.observation(obs), info

    def observation(self, observation: ObsType) -> Any:
        if self._current is None:
            raise ResetNeeded("InstructionEmbeddingWrapper: call reset() before step()")
        if self.flatten:
            return np.concatenate([np.asarray(observation), self._current]).astype(self.observation_space.dtype, copy=False)
        if isinstance(observation, dict):
            return {**observation, "instruction": self._current.copy()}
        return {"state": observation, "instruction": self._current.copy()}
