"""LoRA adapters in peft's own on-disk format, and helpers to make and save them with peft.

A saved adapter is a directory with ``adapter_config.json`` and ``adapter_model.safetensors``,
exactly what ``PeftModel.save_pretrained`` writes (``PeftModel.from_pretrained`` loads ours
back). Only plain LoRA on ``nn.Linear`` is accepted: DoRA, LoRA biases, trained biases,
``modules_to_save`` and ``fan_in_fan_out`` are refused with :class:`BankFormatError`.
peft itself is imported only by :func:`make_lora`, :func:`save_adapter` and
:meth:`LoRAAdapter.from_peft_model` (it is slow to import).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch
from torch import nn

from .errors import AdapterShapeError, BankFormatError
from vlapro_envs.errors import short_repr

from vlapro_envs.storage import atomic_directory, dumps_json, inside, is_finite_number, read_bytes, read_json, sha256_bytes

__all__ = ["LoRALayer", "LoRAAdapter", "make_lora", "save_adapter", "linear_names", "CONFIG_FILE", "WEIGHTS_FILE"]

MAX_LORA_ALPHA = 1e6
"""Largest ``|lora_alpha|`` (and ``alpha_pattern`` value) accepted: beyond it the fused float32
outputs overflow to inf/NaN for ordinary weights (peft's own defaults are 8-64)."""

CONFIG_FILE = "adapter_config.json"
WEIGHTS_FILE = "adapter_model.safetensors"
_KEY = re.compile(r"^(?:base_model\.model\.)?(?P<name>.+)\.lora_(?P<ab>[AB])(?:\.[^.]+)?\.weight$")


def linear_names(module: nn.Module) -> list[str]:
    """Names of every ``nn.Linear`` inside ``module`` (the default LoRA targets)."""
    return [name for name, m in module.named_modules() if isinstance(m, nn.Linear) and name]


def _pattern_get(patterns: Mapping[str, Any], name: str, default: Any) -> Any:
    """peft's ``get_pattern_key`` rule: a pattern matches a name ending in ``.<pattern>``."""
    for key, value in patterns.items():
        try:
            hit = re.match(rf"(.*\.)?({key})$", name)
        except (re.error, TypeError, RecursionError):
            raise BankFormatError(f"adapter config pattern {short_repr(key)} is not a valid regular expression") from None
        if hit:
            return value
    return default


@dataclass(frozen=True)
class LoRALayer:
    """One adapted linear layer: ``delta W = scaling * B @ A`` with A (r, in), B (out, r)."""

    A: torch.Tensor
    B: torch.Tensor
    scaling: float

    @property
    def rank(self) -> int:
        return int(self.A.shape[0])

    def delta(self) -> torch.Tensor:
        return self.scaling * (self.B.double() @ self.A.double())


class LoRAAdapter:
    """A task's LoRA: its layers (module name -> :class:`LoRALayer`) and its peft config dict.

    Example:
        >>> ad = LoRAAdapter.from_state_dict(
        ...     {"base_model.model.0.lora_A.weight": torch.ones(2, 3),
        ...      "base_model.model.0.lora_B.weight": torch.ones(4, 2)}, lora_alpha=4)
        >>> ad.layers["0"].scaling, ad.layers["0"].rank
        (2.0, 2)
    """

    def __init__(self, layers: Mapping[str, LoRALayer], config: Mapping[str, Any]) -> None:
        if not layers:
            raise BankFormatError("an adapter must adapt at least one layer; got none")
        self.layers = dict(layers)
        self.config = dict(config)

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_state_dict(
        cls,
        state_dict: Mapping[str, torch.Tensor],
        lora_alpha: float | None = None,
        config: Mapping[str, Any] | None = None,
        where: str = "state dict",
    ) -> "LoRAAdapter":
        """From peft's LoRA state dict (``get_peft_model_state_dict`` keys) and its config.

        Without ``config``, ``lora_alpha`` is required and the rank is read from the tensors
        (per-layer ranks that differ from the first go into ``rank_pattern``).
        """
        pairs: dict[str, dict[str, torch.Tensor]] = {}
        for key, tensor in state_dict.items():
            m = _KEY.match(key)
            if m is None:
                raise BankFormatError(
                    f"{where}: key {short_repr(key)} is not a LoRA A/B weight; only plain LoRA on nn.Linear "
                    "is supported (no biases, DoRA magnitudes, embeddings or modules_to_save)"
                )
            if not isinstance(tensor, torch.Tensor) or tensor.ndim != 2:
                raise BankFormatError(f"{where}: {short_repr(key)} must be a 2-D tensor, got {short_repr(getattr(tensor, 'shape', tensor))}")
            if not tensor.dtype.is_floating_point:
                raise BankFormatError(f"{where}: tensor {short_repr(key)} has dtype {tensor.dtype}; LoRA weights are "
                                      "floating point (float16, bfloat16, float32 or float64), never cast from another type")
            if not torch.isfinite(tensor).all():
                raise BankFormatError(f"{where}: {key!r} holds NaN or inf")
            pairs.setdefault(m["name"], {})[m["ab"]] = tensor.detach()
        if config is None:
            if not is_finite_number(lora_alpha) or abs(lora_alpha) > MAX_LORA_ALPHA:
                raise BankFormatError(
                    f"{where}: a bare state dict needs lora_alpha, a finite number with |lora_alpha| <= "
                    f"{MAX_LORA_ALPHA:g}; got {short_repr(lora_alpha)}"
                )
            ranks = {n: int(p["A"].shape[0]) for n, p in pairs.items() if "A" in p}
            r0 = next(iter(ranks.values()), 0)
            config = {
                "peft_type": "LORA", "task_type": None, "base_model_name_or_path": None,
                "inference_mode": True, "r": r0, "lora_alpha": lora_alpha, "lora_dropout": 0.0,
                "target_modules": sorted(pairs), "bias": "none", "use_rslora": False,
                "use_dora": False, "fan_in_fan_out": False, "modules_to_save": None,
                "rank_pattern": {f"^{re.escape(n)}": r for n, r in ranks.items() if r != r0},
                "alpha_pattern": {},
            }
        r, alpha, rslora, rank_pattern, alpha_pattern = _check_config(config, where)
        layers = {}
        for name, p in sorted(pairs.items()):
            if set(p) != {"A", "B"}:
                raise BankFormatError(f"{where}: layer {name!r} has lora_{''.join(p)} but not both A and B")
            A, B = p["A"], p["B"]
            rank = _pattern_get(rank_pattern, name, r)
            if A.shape[0] != rank or B.shape[1] != rank:
                raise BankFormatError(
                    f"{where}: layer {name!r} has A {tuple(A.shape)} and B {tuple(B.shape)}; "
                    f"the config gives it rank {rank}"
                )
            a = _pattern_get(alpha_pattern, name, alpha)
            scaling = a / math.sqrt(rank) if rslora else a / rank
            big_b = float(B.abs().max()) if B.numel() else 0.0
            big_a = float(A.abs().max()) if A.numel() else 0.0
            if big_b * abs(scaling) > 1e30 or big_a > 1e30:
                raise BankFormatError(
                    f"{where}: layer {short_repr(name)}: |scaling * B| or |A| exceeds 1e30 (lora_alpha {a:g}); "
                    "the fused float32 outputs would overflow to inf/NaN"
                )
            layers[name] = LoRALayer(A.contiguous(), B.contiguous(), float(scaling))
        return cls(layers, config)

    @classmethod
    def from_dir(cls, path: str | Path, expected_sha256: Mapping[str, str] | None = None, *,
                 within: str | Path | None = None) -> "LoRAAdapter":
        """Read a peft adapter directory; verify sha256 of its two files when given.

        ``within``: a folder (the bank) that both files must stay inside once symlinks are resolved.
        """
        from safetensors import SafetensorError
        from safetensors.torch import load as st_load

        from .errors import ChecksumError

        path = Path(path)
        blobs = {}
        for fname in (CONFIG_FILE, WEIGHTS_FILE):
            fpath = path / fname
            if within is not None:
                root = Path(within)
                fpath = inside(root, str(fpath.relative_to(root)), path, error=BankFormatError)
            data = read_bytes(fpath, f"adapter file {fname}", error=BankFormatError)
            if expected_sha256 is not None:
                want = expected_sha256.get(fname)
                got = sha256_bytes(data)
                if want != got:
                    raise ChecksumError(
                        f"{path / fname}: sha256 is {got}, bank.json records {want}; the file is corrupt or was changed"
                    )
            blobs[fname] = data
        config = read_json(path / CONFIG_FILE, "adapter config", blobs[CONFIG_FILE], error=BankFormatError)
        try:
            tensors = st_load(blobs[WEIGHTS_FILE])
        except (SafetensorError, ValueError, OSError) as exc:
            raise BankFormatError(f"{path / WEIGHTS_FILE}: not a readable safetensors file: {exc}") from None
        for key, t in tensors.items():
            if not t.dtype.is_floating_point:
                raise BankFormatError(f"{path / WEIGHTS_FILE}: tensor {short_repr(key)} has dtype {t.dtype}; LoRA weights "
                                      "are floating point (float16, bfloat16, float32 or float64), never cast from another type")
        return cls.from_state_dict(tensors, config=config, where=str(path))

    @classmethod
    def from_peft_model(cls, model: Any, adapter_name: str = "default") -> "LoRAAdapter":
        """From a live ``PeftModel`` (its LoRA tensors and config for ``adapter_name``)."""
        from peft import get_peft_model_state_dict

        if adapter_name not in getattr(model, "peft_config", {}):
            raise BankFormatError(
                f"peft model has no adapter {adapter_name!r}; it has {list(getattr(model, 'peft_config', {}))}"
            )
        sd = get_peft_model_state_dict(model, adapter_name=adapter_name)
        config = _jsonable(model.peft_config[adapter_name].to_dict())
        return cls.from_state_dict(sd, config=config, where=f"peft model adapter {adapter_name!r}")

    @classmethod
    def coerce(cls, obj: Any, lora_alpha: float | None = None, where: str = "adapter") -> "LoRAAdapter":
        """Accept a :class:`LoRAAdapter`, a peft adapter directory, a ``PeftModel`` or a state dict."""
        if isinstance(obj, LoRAAdapter):
            return obj
        if isinstance(obj, (str, Path)):
            return cls.from_dir(obj)
        if hasattr(obj, "peft_config"):
            return cls.from_peft_model(obj)
        if isinstance(obj, Mapping):
            return cls.from_state_dict(obj, lora_alpha=lora_alpha, where=where)
        raise BankFormatError(
            f"{where}: expected a peft adapter directory, a PeftModel, a LoRA state dict or a "
            f"LoRAAdapter, got {type(obj).__name__}"
        )

    # ----------------------------------------------------------------- saving and checks
    def state_dict(self) -> dict[str, torch.Tensor]:
        """peft-keyed tensors (``base_model.model.<name>.lora_A.weight``), contiguous, on CPU."""
        out = {}
        for name, layer in self.layers.items():
            out[f"base_model.model.{name}.lora_A.weight"] = layer.A.detach().cpu().contiguous()
            out[f"base_model.model.{name}.lora_B.weight"] = layer.B.detach().cpu().contiguous()
        return out

    def write(self, path: str | Path) -> dict[str, str]:
        """Write the two peft files into the (existing or new) directory; returns their sha256."""
        from safetensors.torch import save as st_save

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        blobs = {
            CONFIG_FILE: dumps_json(_jsonable(self.config)).encode(),
            WEIGHTS_FILE: st_save(self.state_dict(), metadata={"format": "pt"}),
        }
        for fname, data in blobs.items():
            (path / fname).write_bytes(data)
        return {fname: sha256_bytes(data) for fname, data in blobs.items()}

    def check_module(self, module: nn.Module, where: str = "adapter") -> None:
        """Raise :class:`AdapterShapeError` unless every layer is an ``nn.Linear`` of ``module`` of matching shape."""
        for name, layer in self.layers.items():
            try:
                target = module.get_submodule(name)
            except AttributeError:
                raise AdapterShapeError(
                    f"{where}: layer {name!r} does not exist in the module "
                    f"({type(module).__name__}, linear layers: {linear_names(module)[:12]})"
                ) from None
            if not isinstance(target, nn.Linear):
                raise AdapterShapeError(f"{where}: layer {name!r} is a {type(target).__name__}, not an nn.Linear")
            want_a = (layer.rank, target.in_features)
            want_b = (target.out_features, layer.rank)
            if tuple(layer.A.shape) != want_a or tuple(layer.B.shape) != want_b:
                raise AdapterShapeError(
                    f"{where}: layer {name!r} is Linear({target.in_features}, {target.out_features}); the "
                    f"adapter has A {tuple(layer.A.shape)} and B {tuple(layer.B.shape)}, expected A "
                    f"{want_a} and B {want_b} (an adapter for another architecture?)"
                )

    def shapes(self) -> dict[str, list[list[int]]]:
        return {n: [list(l.A.shape), list(l.B.shape)] for n, l in self.layers.items()}


def _check_config(config: Any, where: str):
    if not isinstance(config, Mapping):
        raise BankFormatError(f"{where}: adapter config must be a JSON object, got {type(config).__name__}")

    def bad(key, msg):
        raise BankFormatError(f"{where}: adapter config {key!r} {msg} (got {short_repr(config.get(key))})")

    if str(config.get("peft_type", "")).upper() not in ("LORA", "PEFTTYPE.LORA"):
        bad("peft_type", "must be 'LORA'")
    r = config.get("r")
    if isinstance(r, bool) or not isinstance(r, int) or r < 1:
        bad("r", "must be an int >= 1")
    alpha = config.get("lora_alpha")
    if not is_finite_number(alpha) or abs(alpha) > MAX_LORA_ALPHA:
        bad("lora_alpha", f"must be a finite number with |lora_alpha| <= {MAX_LORA_ALPHA:g}")
    for key, ok in (
        ("use_dora", (False, None)),
        ("lora_bias", (False, None)),
        ("fan_in_fan_out", (False, None)),
        ("bias", ("none", None)),
    ):
        if config.get(key) not in ok:
            bad(key, f"is not supported; allowed: {list(ok)}")
    if config.get("modules_to_save"):
        bad("modules_to_save", "is not supported (only LoRA A/B weights are stored)")
    rslora = config.get("use_rslora") or False
    if not isinstance(rslora, bool):
        bad("use_rslora", "must be a bool")
    patterns = []
    for key in ("rank_pattern", "alpha_pattern"):
        p = config.get(key) or {}
        if not isinstance(p, Mapping) or not all(
            is_finite_number(v) and abs(v) <= MAX_LORA_ALPHA and (key != "rank_pattern" or (isinstance(v, int) and v >= 1))
            for v in p.values()
        ):
            bad(key, "must map patterns to finite numbers (ranks: ints >= 1; alphas: |a| <= 1e6)")
        patterns.append(dict(p))
    return r, float(alpha), rslora, patterns[0], patterns[1]


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (set, frozenset)):
        return sorted(_jsonable(v) for v in obj)
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, str):
        return str(obj)  # str enums (peft's PeftType) become plain strings
    if obj is None or isinstance(obj, (bool, int, float)):
        return obj
    return json.loads(json.dumps(obj, default=str))


def make_lora(
    module: nn.Module,
    r: int = 8,
    alpha: float = 16,
    target_modules: Iterable[str] | None = None,
    dropout: float = 0.0,
    init_lora_weights: bool | str = True,
    copy: bool = True,
):
    """Wrap (a deep copy of, by default) ``module`` with peft LoRA for training; returns the ``PeftModel``.

    ``target_modules`` defaults to every ``nn.Linear``. Train it with any loop, then store it
    with :func:`save_adapter` or pass it straight to ``ProceduralMemoryBank.add``.
    """
    import copy as _copy

    from peft import LoraConfig, get_peft_model

    if not isinstance(module, nn.Module):
        raise AdapterShapeError(f"module must be a torch nn.Module, got {type(module).__name__}")
    if isinstance(r, bool) or not isinstance(r, int) or r < 1:
        raise AdapterShapeError(f"r must be an int >= 1, got {r!r}")
    targets = list(target_modules) if target_modules is not None else linear_names(module)
    if not targets:
        raise AdapterShapeError(f"{type(module).__name__} has no nn.Linear layers to adapt")
    config = LoraConfig(
        r=r, lora_alpha=alpha, target_modules=targets, lora_dropout=dropout,
        init_lora_weights=init_lora_weights, bias="none",
    )
    return get_peft_model(_copy.deepcopy(module) if copy else module, config)


def save_adapter(peft_model: Any, path: str | Path, adapter_name: str = "default") -> Path:
    """Save one adapter of a ``PeftModel`` atomically, in peft's format (its own ``save_pretrained``), its
    ``target_modules`` sorted, so that the same adapter writes the same bytes in any process."""
    path = Path(path)
    with atomic_directory(path) as tmp:
        peft_model.save_pretrained(str(tmp), selected_adapters=[adapter_name], safe_serialization=True)
        if adapter_name != "default":  # peft nests non-default adapters in a sub-folder
            sub = tmp / adapter_name
            for f in sub.iterdir():
                f.rename(tmp / f.name)
            sub.rmdir()
        cfg = json.loads((tmp / CONFIG_FILE).read_text(encoding="utf-8"))
        if isinstance(cfg.get("target_modules"), list):  # peft writes its set in hash order: a process's PYTHONHASHSEED
            cfg["target_modules"] = sorted(cfg["target_modules"])
            (tmp / CONFIG_FILE).write_text(json.dumps(cfg, indent=2, sort_keys=True), encoding="utf-8")  # as peft does
        LoRAAdapter.from_dir(tmp)  # refuse now what a bank would refuse later
    return path
