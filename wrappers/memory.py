"""VLA-Pro's online adaptation as a wrapper: retrieve and load a fused LoRA for every action chunk."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
from gymnasium.core import ActType, ObsType
from gymnasium.error import ResetNeeded

from vlapro_envs.schema import ProceduralState
from vlapro_envs.policies.extractors import append_dedup

from .errors import InfoContractError, WrapperArgumentError

if TYPE_CHECKING:  # torch is imported only when a module is given
    from torch import nn

    from vlapro_envs.memory.bank import ProceduralMemoryBank
    from vlapro_envs.memory.fusion import FusedLoRAHandle
    from vlapro_envs.memory.retrieval import RetrievalConfig, RetrievedMemory

__all__ = ["ProceduralMemoryWrapper", "retrieve_memories"]



def retrieve_memories(bank: "ProceduralMemoryBank", query: ProceduralState, config: "RetrievalConfig") -> list["RetrievedMemory"]:
    """VLA-Pro eq. 4-6 with ``config``'s k, temperature and floor: top-k memories and their ``alpha_j``.

    Several wrappers with different ``k``/``temperature``/``min_score`` can share one bank: the
    settings travel with the call. ``k`` is capped at the bank's size. Returns ``[]`` when no
    memory reaches ``config.min_score``.
    """
    return bank.retrieve(query, config=config)


class ProceduralMemoryWrapper(gym.Wrapper[ObsType, ActType, ObsType, ActType], gym.utils.RecordConstructorArgs):
    """Runs every action chunk under the fused LoRA of its retrieved procedural memories.

    This implements the online part of VLA-Pro, Algorithm 1 lines 8-15 (sec. 3.2-3.3): at
    ``reset`` and every ``chunk_len`` env steps after it (a *chunk boundary*), the wrapper

    1. extracts the query state ``z_hat_t = E(O_t, l, H_<t)`` (eq. 3) from the latest observation
       and ``info``, the episode's instruction (``info["instruction"]``, given to
       ``extractor.reset``) and ``H_<t``, the earlier query states with repeats removed;
    2. retrieves the top-k memories of ``bank`` (eq. 4, 5) and their softmax weights (eq. 6),
       with this wrapper's ``k``, ``temperature`` and ``min_score``;
    3. unloads the previous chunk's adapter and loads ``sum_j alpha_j dtheta_j`` on ``module``
       (``FusedLoRAHandle.activate``), so the policy's next ``chunk_len`` forward passes run
       adapted; when no memory reaches ``min_score`` the chunk runs on the base module.

    The adapter is unloaded when the episode ends (terminated or truncated), at the next
    ``reset`` and on ``close``. The observation, action, reward and episode end are the wrapped
    env's, unchanged; ``info["memory"]`` tells, at reset and after every step, what the next
    action runs under:

    * ``query_state``: the chunk's query state (a dict of the five fields);
    * ``tasks``, ``scores``, ``weights``: the retrieved memories, best first (eq. 4 scores,
      eq. 6 weights; empty when ``min_score`` rejected all);
    * ``chunk_index`` (0 at reset), ``retrieved_this_step`` (a boundary was crossed here),
      ``active`` (a fused adapter is loaded on ``module`` now);
    * ``gated`` (the ``gate`` judged this chunk's retrieval unsure, so it runs the base: the
      retrieved memories are still reported, none is loaded) and ``gate_features`` (what the
      gate read, a dict; ``None`` without a gate).

    The env must keep the suite's ``info`` contract (``instruction``; ``procedural_state`` for
    an :class:`~vlapro_envs.policies.OracleExtractor`); the wrapper imports nothing of the suite.

    Args:
        env: the env to wrap.
        bank: the :class:`vlapro_envs.memory.ProceduralMemoryBank` of seen tasks.
        extractor: a :class:`~vlapro_envs.policies.extractors.ProceduralStateExtractor` (oracle, VLM, learned).
        module: the policy's torch module whose ``nn.Linear`` layers the bank's adapters adapt
            (a base policy, SB3's ``model.policy``), or a :class:`vlapro_envs.memory.FusedLoRAHandle` already
            attached to it (e.g. ``mode="merged"``), or ``None`` to annotate retrieval only. A
            module is attached here (``vlapro_envs.memory.attach``, which raises
            :class:`vlapro_envs.memory.AdapterShapeError` for layers it lacks) and detached on ``close``.
            One module serves one wrapper at a time.
        k: memories fused per chunk (paper: 2 on RLBench, 1 on RoboTwin); capped at the bank's size.
        chunk_len: the policy's action chunk length ``H``: env steps per retrieval.
        temperature: softmax temperature of eq. 6 (1.0: the paper's plain softmax).
        min_score: memories scoring below it are not fused; ``None``: no floor.
        gate: a :class:`vlapro_envs.policies.gate.RetrievalGate` (beyond the paper): per chunk, from
            the top-1 score, the top-1/top-2 margin and action agreement, it either lets the fused
            memories run or runs the base; ``None``: always fuse (the paper).

    ``env.spec`` is ``None``: the bank, extractor and module are live objects (tensors, clients)
    that Gymnasium would deep-copy on every ``spec`` access and cannot write to JSON, so no spec
    could rebuild the wrapper (the scalar arguments are still kept by ``RecordConstructorArgs``).

    Example:
        >>> import tempfile, gymnasium as gym, torch
        >>> from torch import nn
        >>> from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, ProceduralState, make_lora, save_adapter
        >>> from vlapro_envs.policies import OracleExtractor
        >>> _ = torch.manual_seed(0)
        >>> policy = nn.Sequential(nn.Linear(39, 16), nn.Tanh(), nn.Linear(16, 4))
        >>> bank, tmp = ProceduralMemoryBank(ExactMatchEmbedder()), tempfile.TemporaryDirectory()
        >>> for task, action in (("reach", "reach"), ("push", "push")):
        ...     lora = make_lora(policy, r=2, init_lora_weights=False)   # random A and B
        ...     z = ProceduralState("", action, "other", "vertical", "center")
        ...     bank.add(task, [z], save_adapter(lora, f"{tmp.name}/{task}"))  # peft's format
        >>> env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0", max_episode_steps=20), bank,
        ...                               OracleExtractor(), policy, k=2, chunk_len=8)
        >>> obs, info = env.reset(seed=0)
        >>> m = info["memory"]
        >>> m["tasks"], [round(w, 3) for w in m["weights"]], m["active"]
        (['reach', 'push'], [0.608, 0.392], True)
        >>> for _ in range(8):
        ...     obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> info["memory"]["chunk_index"], info["memory"]["retrieved_this_step"]
        (1, True)
        >>> env.close(); tmp.cleanup()
    """

    @property
    def spec(self) -> None:
        """``None``: the bank, extractor and module are live objects a spec cannot hold, so no spec can rebuild
        this wrapper; Gymnasium's ``check_env`` then skips its rebuild checks (as for any env without
        a spec), and wrappers above this one report no spec either."""
        return None

    def __init__(
        self,
        env: gym.Env[ObsType, ActType],
        bank: "ProceduralMemoryBank",
        extractor: Any,
        module: "nn.Module | FusedLoRAHandle | None" = None,
        *,
        k: int = 2,
        chunk_len: int,
        temperature: float = 1.0,
        min_score: float | None = None,
        gate: Any = None,
    ) -> None:
        from vlapro_envs.memory.bank import ProceduralMemoryBank
        from vlapro_envs.memory.errors import EmptyBankError

        if not isinstance(bank, ProceduralMemoryBank):
            raise WrapperArgumentError(f"bank must be a vlapro_envs.memory.ProceduralMemoryBank, got {type(bank).__name__}: {bank!r}")
        if len(bank) == 0:
            raise EmptyBankError("the bank holds no memories; add seen tasks before wrapping")
        if not (callable(extractor) and callable(getattr(extractor, "reset", None))):
            raise WrapperArgumentError(
                "extractor must have reset(instruction) and __call__(obs, info, history) -> ProceduralState "
                f"(vlapro_envs.policies.extractors.ProceduralStateExtractor), got {extractor!r}"
            )
        if isinstance(chunk_len, bool) or not isinstance(chunk_len, int) or chunk_len < 1:
            raise WrapperArgumentError(f"chunk_len must be an int >= 1 (env steps per action chunk), got {chunk_len!r}")
        if gate is not None:
            from vlapro_envs.policies.gate import RetrievalGate

            if not isinstance(gate, RetrievalGate):
                raise WrapperArgumentError(f"gate must be a vlapro_envs.policies.gate.RetrievalGate or None, got {type(gate).__name__}: {gate!r}")
        # RetrievalConfig checks k >= 1, temperature > 0 and a finite min_score (RetrievalError).
        config = dataclasses.replace(bank.config, k=k, temperature=temperature, min_score=min_score)

        gym.utils.RecordConstructorArgs.__init__(
            self, k=k, chunk_len=chunk_len, temperature=temperature, min_score=min_score
        )
        gym.Wrapper.__init__(self, env)

        self.bank = bank
        self.extractor = extractor
        self.config = config
        self.chunk_len = chunk_len
        self.gate = gate
        self._gated = False
        self._gate_features: dict[str, Any] | None = None
        self.handle, self._owns_handle = self._attach(module, bank)
        self.module = None if self.handle is None else self.handle.module

        self._history: list[ProceduralState] = []
        self._steps = 0
        self._chunk = -1
        self._query: ProceduralState | None = None
        self._retrieved: list[RetrievedMemory] = []
        self._needs_reset = True

    @staticmethod
    def _attach(module: Any, bank: "ProceduralMemoryBank") -> tuple["FusedLoRAHandle | None", bool]:
        if module is None:
            return None, False
        from vlapro_envs.memory.errors import FusionError
        from vlapro_envs.memory.fusion import FusedLoRAHandle, attach

        if isinstance(module, FusedLoRAHandle):
            missing = [t for t in bank.tasks if t not in module.tasks]
            if missing:
                raise FusionError(
                    f"the handle given as module lacks the bank's tasks {missing[:10]}; it holds {module.tasks[:10]} "
                    "(attach it again after adding tasks)"
                )
            return module, False
        return attach(module, bank), True

    # ----------------------------------------------------------------- Algorithm 1
    @property
    def history(self) -> tuple[ProceduralState, ...]:
        """``H_<t`` so far: the episode's query states, consecutive repeats removed."""
        return tuple(self._history)

    def _begin_chunk(self, obs: Any, info: dict[str, Any]) -> None:
        """Algorithm 1 lines 9-13: extract ``z_hat_t`` (eq. 3), retrieve (eq. 4, 5), weigh (eq. 6), load."""
        query = self.extractor(obs, info, tuple(self._history))
        if not isinstance(query, ProceduralState):
            raise WrapperArgumentError(f"the extractor must return a ProceduralState, got {type(query).__name__}: {query!r}")
        self._query = query
        self._retrieved = retrieve_memories(self.bank, query, self.config)
        self._chunk += 1
        self._gated, self._gate_features = False, None
        if self.gate is not None and self._retrieved:
            from vlapro_envs.policies.gate import gate_features

            two = dataclasses.replace(self.config, k=min(2, len(self.bank)), min_score=None)
            feats = gate_features(query, self.bank.retrieve(query, config=two))
            self._gate_features = feats.to_dict()
            self._gated = not self.gate.opens(feats)
        if self.handle is not None and self._retrieved and not self._gated:
            self.handle.activate({r.task: r.weight for r in self._retrieved})
        append_dedup(self._history, query)

    def episode_state(self) -> dict[str, Any]:
        """A copy of this episode's retrieval state at the current step, for :meth:`restore_episode_state`.

        What the next chunk boundary reads and writes: ``H_<t`` (``history``), the step count,
        the chunk index, the current chunk's query state, retrieved memories and gate verdict
        (with the features it read). The extractor's own per-episode state is not in it: the
        caller copies the extractor (:func:`vlapro_envs.experiments.gate_fit.copy_extractor`).
        Used to branch an episode at a chunk boundary with the wrapped env's snapshot
        (:func:`vlapro_envs.envstate.snapshot_episode`).
        """
        if self._needs_reset:
            raise ResetNeeded("ProceduralMemoryWrapper.episode_state: no episode is running (reset() first)")
        return {"history": list(self._history), "steps": self._steps, "chunk": self._chunk, "query": self._query,
                "retrieved": list(self._retrieved), "gated": self._gated,
                "gate_features": None if self._gate_features is None else dict(self._gate_features)}

    def restore_episode_state(self, state: dict[str, Any], extractor: Any) -> None:
        """Continue another wrapper's episode from its :meth:`episode_state` with ``extractor`` (in that
        episode's state) as this wrapper's extractor; the wrapped env must hold the same episode
        (:func:`vlapro_envs.envstate.restore_episode`). The current chunk's fused adapter, if this wrapper
        has a module, is loaded as that episode had it."""
        if not (callable(extractor) and callable(getattr(extractor, "reset", None))):
            raise WrapperArgumentError(f"extractor must have reset(instruction) and __call__, got {extractor!r}")
        self._end_chunk()
        self.extractor = extractor
        self._history = list(state["history"])
        self._steps = int(state["steps"])
        self._chunk = int(state["chunk"])
        self._query = state["query"]
        self._retrieved = list(state["retrieved"])
        self._gated = bool(state["gated"])
        self._gate_features = None if state["gate_features"] is None else dict(state["gate_features"])
        self._needs_reset = False
        if self.handle is not None and self._retrieved and not self._gated:
            self.handle.activate({r.task: r.weight for r in self._retrieved})

    def _end_chunk(self) -> None:
        """Algorithm 1 line 14: unload the fused adapter; the module is the base model again."""
        if self.handle is not None and self.handle.active:
            self.handle.deactivate()

    def _annotate(self, info: dict[str, Any], retrieved: bool) -> dict[str, Any]:
        info["memory"] = {
            "query_state": None if self._query is None else self._query.to_dict(),
            "tasks": [r.task for r in self._retrieved],
            "scores": [r.score for r in self._retrieved],
            "weights": [r.weight for r in self._retrieved],
            "chunk_index": self._chunk,
            "retrieved_this_step": retrieved,
            "active": bool(self.handle is not None and self.handle.active),
            "gated": self._gated,
            "gate_features": self._gate_features,
        }
        return info

    # ----------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[ObsType, dict[str, Any]]:
        """Reset the env, start the extractor on the new instruction and retrieve for chunk 0."""
        self._end_chunk()
        obs, info = self.env.reset(seed=seed, options=options)
        if "instruction" not in info:
            raise InfoContractError(
                f"ProceduralMemoryWrapper needs info['instruction'] at reset (the suite's info contract); "
                f"this env's info has {sorted(info)}"
            )
        self._history = []
        self._steps = 0
        self._chunk = -1
        self._query = None
        self._retrieved = []
        self._needs_reset = False
        self.extractor.reset(info["instruction"])
        self._begin_chunk(obs, info)
        return obs, self._annotate(info, True)

    def step(self, action: ActType) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env; at a chunk boundary unload the old adapter and load the next chunk's."""
        if self._needs_reset:
            raise ResetNeeded("ProceduralMemoryWrapper: call reset() before step() (and after an episode ends)")
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        boundary = False
        if terminated or truncated:
            self._end_chunk()
            self._needs_reset = True
        elif self._steps % self.chunk_len == 0:
            self._end_chunk()
            self._begin_chunk(obs, info)
            boundary = True
        return obs, reward, terminated, truncated, self._annotate(info, boundary)

    def close(self) -> None:
        """Unload the adapter, detach from the module if this wrapper attached it, close the env."""
        self._end_chunk()
        if self.handle is not None and self._owns_handle:
            self.handle.detach()
        self._needs_reset = True
        super().close()
