"""VLA-Pro's procedural memory for a LeRobot policy: one peft LoRA per seen task, trained with the policy's own loss.

:func:`train_policy_bank` reads a LeRobotDataset exported by ``vlapro demos --format lerobot``
and a policy trained on it (a ``lerobot-train`` ``pretrained_model`` folder) and writes the
:class:`~vlapro_envs.memory.ProceduralMemoryBank` that ``Method("lerobot", params=(("memory",
True),))`` loads from ``<run>/bank``. For each task of the dataset (in the order of its episodes):

* ``D_i``, the task's procedural states: the dataset's ``procedural_state.<field>`` codes decoded
  with the code tables of ``meta/vlapro.json`` (:func:`decode_states`), each distinct state once,
  in order of first appearance;
* ``dtheta_i``, a LoRA of rank ``r`` on the policy model's ``nn.Linear`` layers
  (:func:`lora_targets`; :func:`vlapro_envs.memory.make_lora`, i.e. peft), trained ``steps``
  Adam steps on that task's episodes with the policy's own ``forward`` loss (ACT: L1 on the action
  chunk + KL), through its saved preprocessor and LeRobot's ``delta_timestamps`` for the policy.

Needs LeRobot and peft (``tools/lerobot_lane.sh`` builds such a venv); :func:`decode_states` and
:func:`lora_targets` are plain code.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError, check_int, check_number
from vlapro_envs.schema import FIELDS

__all__ = ["decode_states", "lora_targets", "train_policy_bank"]


def decode_states(codes: Mapping[str, Sequence[Any]], tables: Mapping[str, Sequence[str]]) -> list[dict[str, str]]:
    """Distinct procedural states of a run of frames, in order of first appearance.

    ``codes``: ``procedural_state.<field>`` (or ``<field>``) -> one int code per frame; ``tables``:
    ``meta/vlapro.json``'s ``codes`` (field -> values in code order).

    Example:
        >>> t = {"subtask": ["a", "b"], "action": ["push", "reach"], "entity_shape": ["other"],
        ...      "ee_orientation": ["vertical"], "target_point": ["center"]}
        >>> c = {"subtask": [0, 0, 1], "action": [1, 1, 0], "entity_shape": [0] * 3, "ee_orientation": [0] * 3,
        ...      "target_point": [0] * 3}
        >>> [s["action"] for s in decode_states(c, t)]
        ['reach', 'push']
    """
    cols = {}
    for f in FIELDS:
        col = codes.get(f"procedural_state.{f}", codes.get(f))
        if col is None:
            raise ConfigError("codes", sorted(codes), f"must hold procedural_state.{f}")
        cols[f] = [int(np.asarray(v).reshape(-1)[0]) for v in col]
    n = {len(c) for c in cols.values()}
    if len(n) != 1:
        raise ConfigError("codes", {f: len(c) for f, c in cols.items()}, "must give every field the same number of frames")
    out: list[dict[str, str]] = []
    seen: set[tuple[str, ...]] = set()
    for t in range(n.pop()):
        try:
            state = {f: str(tables[f][cols[f][t]]) for f in FIELDS}
        except (IndexError, KeyError):
            raise ConfigError("codes", {f: cols[f][t] for f in FIELDS},
                              "must index the code tables of meta/vlapro.json (another dataset's tables?)") from None
        key = tuple(state[f] for f in FIELDS)
        if key not in seen:
            seen.add(key)
            out.append(state)
    return out


def lora_targets(model: Any) -> list[str]:
    """The ``nn.Linear`` layers a LoRA of ``model`` adapts: all but ``nn.MultiheadAttention``'s ``out_proj``,
    whose weight attention reads directly (its ``forward`` never runs, so an adapter there would do nothing)."""
    from torch import nn

    mha = {name for name, m in model.named_modules() if isinstance(m, nn.MultiheadAttention)}
    return [name for name, m in model.named_modules()
            if isinstance(m, nn.Linear) and name and name.rpartition(".")[0] not in mha]


def train_policy_bank(run: str | Path, dataset_root: str | Path, *, repo_id: str, out: str | Path | None = None,
                      steps: int = 4, batch_size: int = 4, r: int = 4, alpha: float = 8.0, lr: float = 1e-3,
                      device: str = "cpu", embedder: Any = None, seed: int = 0) -> dict[str, Any]:
    """Train one LoRA per task of the dataset on the policy of ``run`` and save the bank (module docstring).

    ``out`` defaults to ``<run>/bank``; ``embedder`` to :class:`~vlapro_envs.memory.ExactMatchEmbedder`
    (no download; pass ``MiniLMEmbedder()`` for the paper's). Returns
    ``{"bank", "tasks", "states", "losses", "layers"}`` (``losses``: task -> the loss at each step).
    """
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, make_lora

    from .policy import load_pretrained

    steps = check_int("steps", steps, low=1)
    batch_size = check_int("batch_size", batch_size, low=1)
    check_number("lr", lr, low=0.0)
    run, dataset_root = Path(run), Path(dataset_root)
    meta_path = dataset_root / "meta" / "vlapro.json"
    if not meta_path.is_file():
        raise ConfigError("dataset_root", str(dataset_root), "must be a LeRobotDataset written by `vlapro demos --format lerobot` "
                          "(it has meta/vlapro.json)")
    meta = json.loads(meta_path.read_text())
    episodes = meta["episodes"]
    tasks = list(dict.fromkeys(e["task"] for e in episodes))
    policy, pre, _ = load_pretrained(run, device)
    ds_meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    delta = resolve_delta_timestamps(policy.config, ds_meta)
    targets = lora_targets(policy.model)
    bank = ProceduralMemoryBank(embedder if embedder is not None else ExactMatchEmbedder())
    losses: dict[str, list[float]] = {}
    states: dict[str, int] = {}
    base = policy.model
    for ti, task in enumerate(tasks):
        eps = [i for i, e in enumerate(episodes) if e["task"] == task]
        ds = LeRobotDataset(repo_id, root=dataset_root, episodes=eps, delta_timestamps=delta)
        cols = {f"procedural_state.{f}": ds.hf_dataset[f"procedural_state.{f}"] for f in FIELDS}
        d_i = decode_states(cols, meta["codes"])
        gen = torch.Generator().manual_seed(seed + ti)
        loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, generator=gen, num_workers=0)
        torch.manual_seed(seed + ti)
        lora = make_lora(base, r=r, alpha=alpha, target_modules=targets)  # a copy of the model, peft LoRA on it
        opt = torch.optim.Adam([p for p in lora.parameters() if p.requires_grad], lr=lr)
        policy.model = lora
        policy.train()
        losses[task] = []
        try:
            it = iter(loader)
            for _ in range(steps):
                try:
                    batch = next(it)
                except StopIteration:
                    it = iter(loader)
                    batch = next(it)
                if pre is not None:
                    batch = pre(batch)
                loss, _ = policy.forward(batch)
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses[task].append(round(float(loss.detach()), 4))
        finally:
            policy.model = base
            policy.eval()
        bank.add(task, d_i, lora)
        states[task] = len(d_i)
    path = bank.save(Path(out) if out is not None else run / "bank")
    return {"bank": str(path), "tasks": tasks, "states": states, "losses": losses, "layers": len(targets)}
