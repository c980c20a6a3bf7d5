"""BehaviorVLA eq. 7 in one native call per env step: the VBE's recurrent step as a C++ kernel.

The fused eager step (:class:`vlapro_envs.policies.vbe._FusedStep`) spends most of its time in some 300
PyTorch calls per env step and in reading 55 MB of fp32 weights at the paper's size (L=8, D=256,
three streams). :class:`NativePhaseStep` runs the same arithmetic -- the same folded weights,
taken from ``_FusedStep`` -- as one call into ``csrc/phase_step.cpp``, compiled on first use with
:func:`torch.utils.cpp_extension.load` (needs a C++ compiler and ninja). The build is cached in
vlapro-envs' one cache folder (:func:`vlapro_envs.cache.cache_dir`: ``$VLAPRO_CACHE``, else
``~/.cache/vlapro-envs``) under ``native/phase_step-<key>/``, where the key hashes the source, the
compiler flags, ``$CXX``, the torch and Python versions and this CPU's ISA flags
(:func:`vlapro_envs.cache.build_key`): a ``-march=native`` build made on another CPU is never
loaded here, and torch's shared ``~/.cache/torch_extensions`` is not used. No environment
variable is changed (``ninja`` is put on ``PATH`` for the build only, then ``PATH`` is restored).

``weights="fp32"`` is exact to float rounding (tested against the whole-sequence forward).
``weights="int8"`` stores the large projections (Mamba in/out projections, eq. 4-5 attention) as
int8 with one fp32 scale per output row, symmetric, weight-only -- activations, the SSM state and
the small ``x_proj`` / ``dt_proj`` stay fp32 -- which cuts the weight traffic per step about 3x (55 MB
-> 17 MB). Its deviation from fp32 is measured in ``benchmarks/bench_phase.py`` and bounded in the
tests. Select an engine with ``VBE.step(..., engine="native")`` / ``"native-int8"``.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from pathlib import Path

import torch
from vlapro_envs.cache import build_key, cache_dir
from vlapro_envs.errors import VLAProError

from .errors import PolicyInputError

__all__ = ["NativePhaseStep", "PhaseKernelUnavailable", "load_extension", "WEIGHTS"]

WEIGHTS = ("fp32", "int8")
_SOURCE = Path(__file__).with_name("csrc") / "phase_step.cpp"
_LOCK = threading.Lock()
_EXT = None
_EXT_ERROR: str | None = None


class PhaseKernelUnavailable(VLAProError, RuntimeError):
    """The native phase step could not be built here (no C++ compiler or ninja); the message says why."""


def load_extension(verbose: bool = False):
    """Build (first call: about 35 s on an idle machine, 90 s under load) or load the cached ``phase_step`` extension and return it."""
    global _EXT, _EXT_ERROR
    with _LOCK:
        if _EXT is not None:
            return _EXT
        if _EXT_ERROR is not None:
            raise PhaseKernelUnavailable(_EXT_ERROR)
        from torch.utils import cpp_extension

        errors = []
        source = _SOURCE.read_bytes()
        # -march=native first (AVX-512 / AVX2 here); a portable build if the compiler refuses it
        for flags in (["-O3", "-march=native", "-mprefer-vector-width=512", "-fopenmp-simd"], ["-O3", "-fopenmp-simd"]):
            key = build_key(source, flags, torch.__version__, os.environ.get("CXX", ""))
            name = "vlapro_phase_step_" + ("native" if "-march=native" in flags else "generic") + f"_{key}"
            build_dir = build_directory(flags)
            try:
                build_dir.mkdir(parents=True, exist_ok=True)
                with _build_lock(build_dir), _ninja_on_path():
                    _EXT = cpp_extension.load(name=name, sources=[str(_SOURCE)], extra_cflags=flags,
                                              build_directory=str(build_dir), verbose=verbose)
                return _EXT
            except Exception as e:  # compiler or ninja missing, or a failed build
                errors.append(f"{' '.join(flags)}: {type(e).__name__}: {str(e).strip()[-400:]}")
        _EXT_ERROR = ("the native phase step (policies/csrc/phase_step.cpp) could not be built; it needs "
                      "a C++ compiler and ninja (pip install ninja). Use engine='fused' instead. "
                      + " | ".join(errors))
        raise PhaseKernelUnavailable(_EXT_ERROR)


def build_directory(flags: list[str]) -> Path:
    """Where the build for ``flags`` on this CPU, torch, Python and source lives (see the module doc)."""
    key = build_key(_SOURCE.read_bytes(), flags, torch.__version__, os.environ.get("CXX", ""))
    return cache_dir("native", f"phase_step-{key}")


@contextlib.contextmanager
def _build_lock(build_dir: Path):
    """Hold an OS file lock on ``<build_dir>/.build.flock`` while torch builds or loads the extension.

    torch's own guard is a ``lock`` file it creates and removes around a build; a build killed
    midway (Ctrl-C, a killed test run) leaves it behind, and every later ``cpp_extension.load`` then
    waits on it forever. This lock is released by the OS when its holder dies, and every build of
    this extension takes it first, so under it a ``lock`` file can only be such a leftover, and it
    is removed. Without ``fcntl`` (Windows) only torch's guard applies.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    with open(build_dir / ".build.flock", "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            (build_dir / "lock").unlink(missing_ok=True)  # a killed build's leftover: nobody else holds it now
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def _ninja_on_path():
    """torch runs ``ninja`` from PATH; the pip-installed one sits beside the interpreter or in the
    ninja package. PATH gets them for the build only and is restored after (held under ``_LOCK``)."""
    dirs = [os.path.dirname(sys.executable)]
    try:
        import ninja

        dirs.append(ninja.BIN_DIR)
    except (ImportError, AttributeError):
        pass
    before = os.environ.get("PATH")
    path = (before or "").split(os.pathsep)
    os.environ["PATH"] = os.pathsep.join([*(d for d in dirs if d not in path), *path])
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("PATH", None)
        else:
            os.environ["PATH"] = before


# per-layer parameter order of csrc/phase_step.cpp (enum P)
_LAYER_KEYS = ("in_w", "in_s", "conv_w", "conv_b", "x_w", "dt_w", "dt_b", "A", "Dp", "out_w", "out_s",
               "va_w", "va_s", "va_b", "q_w", "q_s", "q_b", "kv_w", "kv_s", "kv_b", "o_w", "o_s", "o_b")
_QUANTISED = ("in_w", "out_w", "va_w", "q_w", "kv_w", "o_w")


def quantize_rows(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric per-output-row int8: ``w ~ q * s[..., None]``, ``q`` in [-127, 127]. ``w`` (..., O, I)."""
    s = w.abs().amax(dim=-1).clamp_min(1e-12) / 127.0
    q = torch.round(w / s.unsqueeze(-1)).clamp_(-127, 127).to(torch.int8)
    return q.contiguous(), s.float().contiguous()


class NativePhaseStep:
    """The eq. 2-5 part of :meth:`VBE.step` (all blocks) as one native call; same contract as ``_FusedStep.step``.

    Built from a :class:`vlapro_envs.policies.vbe._FusedStep` (its folded weights, transposed to row-major
    ``(out, in)``); rebuilt by the VBE whenever a parameter changes.
    """

    def __init__(self, fused, weights: str = "fp32"):
        if weights not in WEIGHTS:
            raise PolicyInputError(f"weights must be one of {WEIGHTS}, got {weights!r}")
        if fused.layers and fused.layers[0]["in_w"].device.type != "cpu":
            raise PolicyInputError("the native phase step runs on the CPU; move the VBE to the CPU or use engine='fused'")
        self.ext = load_extension(verbose=bool(os.environ.get("VLAPRO_VERBOSE_BUILD")))
        self.weights = weights
        self.N, self.R, self.H = fused.N, fused.R, fused.H
        self.rms_eps = float(fused.layers[0]["eps"])
        self.ln_eps = float(fused.layers[0]["ln_eps"])
        empty = torch.empty(0)
        params: list[torch.Tensor] = []
        with torch.no_grad():
            for L in fused.layers:
                t = {
                    "in_w": L["in_w"].transpose(1, 2), "conv_w": L["conv_w"].squeeze(1),
                    "conv_b": L["conv_b"].squeeze(1), "x_w": L["x_w"].transpose(1, 2),
                    "dt_w": L["dt_w"].transpose(1, 2), "dt_b": L["dt_b"].squeeze(1),
                    "A": L["A"].squeeze(1), "Dp": L["Dp"].squeeze(1), "out_w": L["out_w"].transpose(1, 2),
                    "va_w": L["va_w"].transpose(1, 2), "va_b": L["va_b"].squeeze(1),
                    "q_w": L["q_w"].t(), "q_b": L["q_b"], "kv_w": L["kv_w"].t(), "kv_b": L["kv_b"],
                    "o_w": L["o_w"].t(), "o_b": L["o_b"],
                }
                t = {k: v.float().contiguous() for k, v in t.items()}
                for k in _QUANTISED:
                    if weights == "int8":
                        t[k], t[k[:-1] + "s"] = quantize_rows(t[k])
                    else:
                        t[k[:-1] + "s"] = empty
                params.extend(t[k] for k in _LAYER_KEYS)
        self.params = params
        self.weight_bytes = sum(p.numel() * p.element_size() for p in params)

    def step(self, v, a, z, hs, ins):
        x = torch.stack([v, a, z]).float().contiguous()
        out = self.ext.phase_step(x, [h.contiguous() for h in hs], [i.contiguous() for i in ins],
                                  self.params, self.N, self.R, self.H, self.rms_eps, self.ln_eps)
        n = len(hs)
        return out[0][2], list(out[1:1 + n]), list(out[1 + n:])
