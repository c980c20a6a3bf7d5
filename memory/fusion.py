"""Fused LoRA on any torch module: ``W x + sum_j alpha_j s_j B_j A_j x`` for one chunk (VLA-Pro eq. 6).

:func:`attach` patches the ``forward`` of every adapted ``nn.Linear`` of a module (the module
keeps its type, parameters and ``state_dict``) and stacks every task's LoRA factors once, for
all layers and both factors together: row t is ``[A of every layer | s B^T of every layer]``,
(n_tasks, r, sum of in_features + sum of out_features), zero-padded to the largest rank.
Activating ``{task: alpha}`` gathers the active tasks' rows (one ``index_select`` of a few KB),
multiplies their B part by alpha and hands each layer its views (one ``split``); no base weight
is copied. Each layer then computes

    y = W x + b + (x A_act^T) (alpha * s * B^T)_act

which is exactly the weighted sum of the *deltas* ``sum_j alpha_j s_j B_j A_j`` (eq. 6 for LoRA;
summing A's and B's separately, as LoraHub does, adds cross terms and is not eq. 6). A *narrow*
layer (its delta at most twice the size of its factors: an input or output projection, never a
square hidden layer) keeps every task's delta ``s B A`` and gets its fused weight
``W + sum_j alpha_j D_j`` written once at activation (:func:`_is_narrow`), a forward of one
``F.linear``; it falls back to the factored path while gradients are needed or after its weight
changed in place. With no active set a layer
runs ``F.linear(x, W, b)``, bit-identical to ``nn.Linear``.

``mode="merged"`` instead writes ``W + sum_j alpha_j s_j B_j A_j`` into one preallocated buffer
per layer at activation (a rank-k*r update; no allocation) and runs a plain ``F.linear``: a
forward as cheap as the base, for a dearer switch. Choose it when a chunk runs many forwards.
"""

from __future__ import annotations

import contextlib
import math
import types
from typing import Any, Iterable, Iterator, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from vlapro_envs.errors import short_repr

from .errors import FusionError, UnknownTaskError
from .lora import LoRAAdapter

__all__ = ["attach", "FusedLoRAHandle", "reference_merged_weights"]

_SLOT = "_memory_fused_slot"
MAX_ALPHA = 1e3
"""Largest ``|alpha|`` accepted by ``activate``: eq. 6's softmax weights lie in [0, 1]; beyond a few
thousand, fused outputs overflow to inf/NaN for ordinary adapters."""


class _Slot:
    __slots__ = ("A", "B", "W", "buf", "scale", "version", "rows")

    def __init__(self) -> None:
        self.A = self.B = self.W = self.buf = self.scale = self.version = self.rows = None


def _factored_forward(self: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    s = self._memory_fused_slot
    A = s.A
    if A is None:
        return F.linear(x, self.weight, self.bias)
    if s.rows is not None and x.shape[:-1] != s.rows:  # activate_batch: one row per sample
        _batch_error(s.rows[0], x)
    W = s.W
    if W is not None and s.version == self.weight._version and not (self.weight.requires_grad and torch.is_grad_enabled()):
        return F.linear(x, W, self.bias)  # a narrow layer, merged at activation (_is_narrow)
    y = F.linear(x, self.weight, self.bias)
    h = F.linear(x, A)
    if s.scale is not None:  # per-sample weights (activate_batch): row i of h scaled by sample i's alphas
        h = h.mul_(s.scale)
    if x.dim() == 2:  # in place on the fresh output: saves an allocation (linear's backward keeps no output)
        return y.addmm_(h, s.B)
    return y + h @ s.B


def _is_narrow(lin: nn.Linear, rank: int) -> bool:
    """Whether factored mode keeps each task's delta ``s B A`` of this layer and merges it at activation.

    A layer is *narrow* when its delta is at most twice the size of its rank-``rank`` factors,
    ``in * out <= 2 rank (in + out)``: an input or output projection a few times wider than the
    rank on one side, never a square hidden layer. Its fused weight ``W + sum_j alpha_j D_j`` is
    then ``k * in * out`` multiply-adds once per activation, no more than two samples' factored
    path (``k rank (in + out)`` each), and its forward is one ``F.linear`` instead of three ops.
    """
    return lin.in_features * lin.out_features <= 2 * rank * (lin.in_features + lin.out_features)


def _batch_error(n: int, x: torch.Tensor) -> None:
    raise FusionError(
        f"activate_batch was given {n} samples' weights, but the layer got input "
        f"{tuple(x.shape)}; the batch must be (n_samples, in_features)"
    )


def _merged_forward(self: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    W = self._memory_fused_slot.W
    return F.linear(x, self.weight if W is None else W, self.bias)


def _adapters_of(bank: Any) -> dict[str, LoRAAdapter]:
    if hasattr(bank, "adapters") and callable(bank.adapters):
        adapters = bank.adapters()
    elif isinstance(bank, Mapping):
        adapters = {t: LoRAAdapter.coerce(a, where=f"adapter of task {t!r}") for t, a in bank.items()}
    else:
        raise FusionError(
            f"bank must be a ProceduralMemoryBank or a mapping task -> adapter, got {type(bank).__name__}"
        )
    if not adapters:
        raise FusionError("the bank holds no adapters; add tasks before attaching")
    return dict(adapters)


def _check_alphas(alphas: Any) -> dict[str, float]:
    if type(alphas) is dict and all(type(a) is float and -MAX_ALPHA <= a <= MAX_ALPHA for a in alphas.values()):
        return dict(alphas)  # the common case in one pass (NaN fails the comparison and gets the full check below)
    if isinstance(alphas, Mapping):
        items = list(alphas.items())
    else:
        try:
            items = [(r.task, r.weight) for r in alphas]
        except (TypeError, AttributeError):
            raise FusionError(
                f"expected {{task: alpha}} or retrieval results (with .task, .weight), got {short_repr(alphas)}"
            ) from None
    out: dict[str, float] = {}
    for task, alpha in items:
        if isinstance(alpha, (bool, str)):
            raise FusionError(f"alpha for task {short_repr(task)} must be a number, got {short_repr(alpha)}")
        try:
            a = float(alpha)
        except (TypeError, ValueError, RuntimeError):
            raise FusionError(f"alpha for task {short_repr(task)} must be a number, got {short_repr(alpha)}") from None
        if not math.isfinite(a):
            raise FusionError(f"alpha for task {short_repr(task)} must be finite, got {short_repr(alpha)}")
        if abs(a) > MAX_ALPHA:
            raise FusionError(
                f"alpha for task {short_repr(task)} must be a finite number with |alpha| <= {MAX_ALPHA:g} "
                f"(eq. 6 weights lie in [0, 1]); got {short_repr(alpha)}"
            )
        if task in out:
            raise FusionError(f"task {short_repr(task)} appears twice in the fused set")
        out[task] = a
    return out


class FusedLoRAHandle:
    """What :func:`attach` returns: switch fused LoRA sets on and off on the attached module.

    Example:
        >>> torch.manual_seed(0) and None
        >>> net = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2))
        >>> ad = {t: LoRAAdapter.from_state_dict({"0.lora_A.weight": torch.randn(2, 4),
        ...                                       "0.lora_B.weight": torch.randn(8, 2)}, lora_alpha=2)
        ...       for t in ("a", "b")}
        >>> h = attach(net, ad)
        >>> x = torch.randn(3, 4); base = net(x)
        >>> with h.fused({"a": 0.7, "b": 0.3}):
        ...     fused = net(x)
        >>> bool((net(x) == base).all()), bool((fused != base).any())
        (True, True)
    """

    def __init__(self, module: nn.Module, adapters: Mapping[str, LoRAAdapter], mode: str = "factored") -> None:
        if not isinstance(module, nn.Module):
            raise FusionError(f"module must be a torch nn.Module, got {type(module).__name__}")
        if mode not in ("factored", "merged"):
            raise FusionError(f"mode must be 'factored' or 'merged', got {mode!r}")
        self.module = module
        self.mode = mode
        self.tasks = list(adapters)
        self._task_index = {t: i for i, t in enumerate(self.tasks)}
        for task, ad in adapters.items():
            ad.check_module(module, where=f"adapter of task {task!r}")
        used = set().union(*(ad.layers for ad in adapters.values()))
        self.layer_names = [n for n, m in module.named_modules() if n in used]
        self._linears = [module.get_submodule(n) for n in self.layer_names]
        for name, lin in zip(self.layer_names, self._linears):
            if _SLOT in lin.__dict__:
                raise FusionError(f"layer {name!r} is already attached to a memory bank; detach() that handle first")
        w0 = self._linears[0].weight
        for name, lin in zip(self.layer_names, self._linears):
            if lin.weight.dtype != w0.dtype or lin.weight.device != w0.device:
                raise FusionError(
                    f"layer {name!r} is {lin.weight.dtype} on {lin.weight.device}; all adapted layers must "
                    f"share one dtype and device ({w0.dtype} on {w0.device})"
                )
        rank = max(l.rank for ad in adapters.values() for l in ad.layers.values())
        n_in = sum(l.in_features for l in self._linears)
        n_out = sum(l.out_features for l in self._linears)
        kw = dict(dtype=w0.dtype, device=w0.device)
        # One stack for all layers and both factors: row t holds [A of every layer | s B^T of every layer].
        self._AB = torch.zeros(len(self.tasks), rank, n_in + n_out, **kw)
        self._slots: list[_Slot] = []
        io, oo = 0, n_in
        for name, lin in zip(self.layer_names, self._linears):
            for t, task in enumerate(self.tasks):
                layer = adapters[task].layers.get(name)
                if layer is not None:
                    r = layer.rank
                    self._AB[t, :r, io : io + lin.in_features] = layer.A.to(**kw)
                    self._AB[t, :r, oo : oo + lin.out_features] = (layer.scaling * layer.B.double()).t().to(**kw)
            self._slots.append(_Slot())
            io += lin.in_features
            oo += lin.out_features
        self._rank = rank
        self._n_in = n_in
        self._sizes = [lin.in_features for lin in self._linears] + [lin.out_features for lin in self._linears]
        self._index_cache: dict[tuple, torch.Tensor] = {}
        # Narrow layers (_is_narrow): every task's delta s B A, (n_tasks, out, in) each.
        self._narrow = [i for i, lin in enumerate(self._linears) if mode == "factored" and _is_narrow(lin, rank)]
        self._deltas = []
        for i in self._narrow:
            lin = self._linears[i]
            d = torch.zeros(len(self.tasks), *lin.weight.shape, **kw)
            for t, task in enumerate(self.tasks):
                layer = adapters[task].layers.get(self.layer_names[i])
                if layer is not None:
                    d[t] = layer.delta().to(**kw)
            self._deltas.append(d.unbind(0))  # views, one per task
        self._active: dict[str, float] = {}
        self._batch: list[dict[str, float]] | None = None
        self._attached = True
        forward = _factored_forward if mode == "factored" else _merged_forward
        for lin, slot in zip(self._linears, self._slots):
            if mode == "merged":
                slot.buf = torch.empty_like(lin.weight, requires_grad=False)
            lin.__dict__[_SLOT] = slot
            lin.forward = types.MethodType(forward, lin)

    # ----------------------------------------------------------------- switching
    @property
    def active(self) -> dict[str, float]:
        """The fused set now active (empty: base model)."""
        return dict(self._active)

    @property
    def active_batch(self) -> list[dict[str, float]] | None:
        """The per-sample sets of :meth:`activate_batch` now active, or ``None``."""
        return None if self._batch is None else [dict(a) for a in self._batch]

    def activate(self, alphas: Mapping[str, float] | Iterable[Any]) -> None:
        """Make every adapted layer compute ``W x + sum_j alpha_j s_j B_j A_j x`` (VLA-Pro eq. 6).

        ``alphas``: ``{task: alpha}`` or retrieval results (``.task``, ``.weight``); an empty set
        restores the base. Replaces any set active before.
        """
        if not self._attached:
            raise FusionError("this handle was detached; attach() the module again")
        alphas = _check_alphas(alphas)
        try:
            idx = [self._task_index[t] for t in alphas]
        except KeyError as exc:
            raise UnknownTaskError(
                f"task {short_repr(exc.args[0])} is not in the attached bank; it holds {short_repr(self.tasks)}"
                " (re-attach after adding tasks)"
            ) from None
        if not idx:
            self.deactivate()
            return
        key = tuple(idx)
        index = self._index_cache.get(key)
        if index is None:
            if len(self._index_cache) > 4096:
                self._index_cache.clear()
            index = self._index_cache[key] = torch.tensor(idx, device=self._AB.device)
        k = len(idx)
        with torch.no_grad():
            coef = torch.tensor(list(alphas.values()), dtype=self._AB.dtype, device=self._AB.device)
            rows = self._AB.index_select(0, index)
            rows[:, :, self._n_in :].mul_(coef.view(k, 1, 1))
            parts = rows.view(k * self._rank, -1).split(self._sizes, 1)
            n = len(self._slots)
            if self.mode == "factored":
                for s, a, b in zip(self._slots, parts[:n], parts[n:]):
                    s.A, s.B, s.scale, s.rows, s.W = a, b, None, None, None
                weights = list(alphas.values())
                for i, deltas in zip(self._narrow, self._deltas):  # narrow layers: W + sum_j alpha_j D_j
                    lin, s = self._linears[i], self._slots[i]
                    if s.buf is None:
                        s.buf = torch.empty_like(lin.weight, requires_grad=False)
                    torch.add(lin.weight, deltas[idx[0]], alpha=weights[0], out=s.buf)
                    for j, w in zip(idx[1:], weights[1:]):
                        s.buf.add_(deltas[j], alpha=w)
                    s.W, s.version = s.buf, lin.weight._version
            else:
                for lin, s, a, b in zip(self._linears, self._slots, parts[:n], parts[n:]):
                    torch.addmm(lin.weight, b.t(), a, out=s.buf)
                    s.W = s.buf
        self._active = alphas
        self._batch = None

    def activate_batch(self, alphas: Sequence[Mapping[str, float] | Iterable[Any]]) -> None:
        """Per-sample fused sets: sample ``i`` of the next forwards computes eq. 6 with ``alphas[i]``.

        VLA-Pro eq. 6 for a batch of episodes that each retrieved their own memories: row ``i``
        of a ``(len(alphas), in_features)`` input gets ``W x_i + sum_j alpha_ij s_j B_j A_j x_i``.
        A batch whose samples all share one set runs the single-set forward (:meth:`activate`).
        Otherwise the union of the tasks named in the batch is gathered once; each layer then adds two
        matmuls whatever the batch or ``k`` (``x A_u^T``, scaled per row by that row's alphas, times
        ``s B_u^T``), so a batch of episodes runs one forward. That forward costs a LoRA of the
        union's rank on every row and on every layer (narrow ones too): more than a batch sharing
        one set, which merges its narrow layers (``benchmarks/bench_eval.py``: 1.46x the base
        against 1.2x at batch 32 with two pairs sharing a task), but less than one forward per
        distinct set or per-set merged weights written at every switch. Samples with equal sets
        share one row of weights. A sample with an empty set runs the base (its alphas are all
        zero). Factored mode only; replaces any set active before.
        """
        if not self._attached:
            raise FusionError("this handle was detached; attach() the module again")
        if self.mode != "factored":
            raise FusionError("activate_batch needs mode='factored' (merged mode holds one weight per layer)")
        if isinstance(alphas, Mapping) or not isinstance(alphas, Sequence) or not alphas:
            raise FusionError(f"alphas must be a non-empty list with one {{task: alpha}} per sample, got {short_repr(alphas)}")
        per = [_check_alphas(a) for a in alphas]
        rows = torch.Size([len(per)])
        groups: dict[frozenset, int] = {}  # samples with equal sets share one row of weights
        group, sets = [], []  # each sample's group; each group's set
        for a in per:
            k = groups.setdefault(frozenset(a.items()), len(sets))
            if k == len(sets):
                sets.append(a)
            group.append(k)
        if len(sets) == 1:  # one set for the whole batch: the single-set forward, rows still checked
            self.activate(per[0])
            if per[0]:
                for s in self._slots:
                    s.rows = rows
                self._active, self._batch = {}, per
            return
        union: dict[Any, int] = {}
        at, cols, vals = [], [], []
        for k, a in enumerate(sets):
            for t, w in a.items():
                at.append(k)
                cols.append(union.setdefault(t, len(union)))
                vals.append(w)
        try:
            idx = [self._task_index[t] for t in union]
        except KeyError as exc:
            raise UnknownTaskError(f"task {exc.args[0]!r} is not in the attached bank; it holds {short_repr(self.tasks)}") from None
        u, r = len(idx), self._rank
        with torch.no_grad():
            kw = dict(dtype=self._AB.dtype, device=self._AB.device)
            coef = torch.zeros(len(sets), u, **kw)  # (n_groups, u): each group's alphas, written in one op
            coef[torch.tensor(at), torch.tensor(cols)] = torch.tensor(vals, **kw)
            stacked = self._AB.index_select(0, torch.tensor(idx, device=self._AB.device))
            parts = stacked.view(u * r, -1).split(self._sizes, 1)
            # (n_samples, u * r): sample i's alpha on task j's r rows
            scale = coef.repeat_interleave(r, dim=1).index_select(0, torch.tensor(group, device=self._AB.device))
            n = len(self._slots)
            for s, a, b in zip(self._slots, parts[:n], parts[n:]):
                s.A, s.B, s.scale, s.rows, s.W = a, b, scale, rows, None
        self._active = {}
        self._batch = per

    def deactivate(self) -> None:
        """Restore the base model exactly (every layer runs its plain ``F.linear`` again)."""
        for s in self._slots:
            s.A = s.B = s.W = s.scale = s.rows = None
        self._active = {}
        self._batch = None

    @contextlib.contextmanager
    def fused(self, alphas: Mapping[str, float] | Iterable[Any]) -> Iterator["FusedLoRAHandle"]:
        """Activate ``alphas`` for one chunk; on exit restore what was active before (usually the base)."""
        previous = self.active
        self.activate(alphas)
        try:
            yield self
        finally:
            if previous:
                self.activate(previous)
            else:
                self.deactivate()

    def detach(self) -> None:
        """Remove the patched forwards; the module is exactly as before :func:`attach`."""
        if not self._attached:
            return
        self.deactivate()
        for lin in self._linears:
            lin.__dict__.pop("forward", None)
            lin.__dict__.pop(_SLOT, None)
        self._attached = False

    def __repr__(self) -> str:
        return (
            f"FusedLoRAHandle(mode={self.mode!r}, tasks={len(self.tasks)}, layers={len(self.layer_names)}, "
            f"active={self._active})"
        )


def attach(module: nn.Module, bank: Any, *, mode: str = "factored") -> FusedLoRAHandle:
    """Attach every adapter of ``bank`` (a ``ProceduralMemoryBank`` or ``{task: adapter}``) to ``module``.

    The adapters are checked against the module first (:class:`~vlapro_envs.memory.errors.AdapterShapeError`).
    The handle snapshots the bank: re-attach after adding tasks.
    """
    return FusedLoRAHandle(module, _adapters_of(bank), mode=mode)


def reference_merged_weights(
    module: nn.Module, bank: Any, alphas: Mapping[str, float]
) -> dict[str, torch.Tensor]:
    """Explicit ``W + sum_j alpha_j s_j B_j A_j`` per adapted layer, in float64 (the test reference)."""
    adapters = _adapters_of(bank)
    alphas = _check_alphas(alphas)
    out: dict[str, torch.Tensor] = {}
    for task, alpha in alphas.items():
        if task not in adapters:
            raise UnknownTaskError(f"task {short_repr(task)} is not in the bank; it holds {short_repr(list(adapters))}")
        for name, layer in adapters[task].layers.items():
            if name not in out:
                out[name] = module.get_submodule(name).weight.detach().double().clone()
            out[name] += alpha * layer.delta().to(out[name].device)
    return out
