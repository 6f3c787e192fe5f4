"""Hand-written CPU kernels (``fused_kernels=true``): LayerNorm + affine + Mish, and LayerNorm + affine + SimNorm,
each in one pass per row, forward and backward; and the pixel encoder's random shift as row copies.

The C++ sources (``csrc/layernorm.cpp``, ``csrc/pixels.cpp``) are compiled on first use with the system C++
compiler (``$CXX`` or ``g++``) against the installed torch, for this CPU's vector instructions, and cached under
``$TDMPC2_CACHE`` (default ``~/.cache/tdmpc2``), like inductor's own kernels. The ops are registered as
``torch.ops.tdmpc2.ln_mish``, ``torch.ops.tdmpc2.ln_simnorm`` and ``torch.ops.tdmpc2.shift_crop`` with fake
(shape) implementations (and autograd for the first two), so they work eagerly, under ``torch.compile`` and under
autocast. Where no compiler is available the build fails with a logged warning and the model falls back to the
plain torch code (``available()`` is false); nothing else changes."""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import torch

log = logging.getLogger(__name__)

# Compiled together into one library: the LayerNorm kernels and the pixel encoder's random shift.
_SOURCES = [Path(__file__).parent / "csrc" / name for name in ("layernorm.cpp", "pixels.cpp")]
_lock = threading.Lock()
_state: dict[str, object] = {}


def _cache_dir() -> Path:
    return Path(os.environ.get("TDMPC2_CACHE", Path.home() / ".cache" / "tdmpc2")) / "kernels"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _build() -> Path:
    """Compile the kernels (once per source, torch version and CPU) and return the shared library's path."""
    cap = torch.backends.cpu.get_cpu_capability()  # "AVX512", "AVX2", "DEFAULT", ...
    src = b"|".join(p.read_bytes() for p in _SOURCES)
    extra = os.environ.get("TDMPC2_CXXFLAGS", "").split()  # e.g. -mno-avx512f: the AVX2 path
    key = hashlib.sha256(b"|".join([src, torch.__version__.encode(), cap.encode(), _cpu_model().encode(),
                                    " ".join(extra).encode()]))
    out_dir = _cache_dir() / key.hexdigest()[:16]
    lib = out_dir / "libtdmpc2_kernels.so"
    if lib.exists():
        return lib
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set $CXX or install g++)")
    torch_dir = Path(torch.__file__).parent
    flags = ["-O3", "-std=c++17", "-shared", "-fPIC", "-fopenmp", "-w"]
    if platform.machine() in ("x86_64", "AMD64"):
        flags.append("-march=native")  # built on the machine that runs it (the cache key includes the CPU)
    if cap != "DEFAULT":
        flags += [f"-DCPU_CAPABILITY={cap}", f"-DCPU_CAPABILITY_{cap}"]
    flags.append(f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}")
    flags += extra
    includes = [f"-I{torch_dir / 'include'}", f"-I{torch_dir / 'include' / 'torch' / 'csrc' / 'api' / 'include'}"]
    libs = [f"-L{torch_dir / 'lib'}", "-lc10", "-ltorch_cpu", f"-Wl,-rpath,{torch_dir / 'lib'}"]
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out_dir, suffix=".so", delete=False) as tmp:
        tmp_path = Path(tmp.name)
    cmd = [cxx, *flags, *includes, *(str(p) for p in _SOURCES), "-o", str(tmp_path), *libs]
    # Visible without logging set up (the build takes 10-30 s, once per machine and torch version).
    print(f"tdmpc2: building the fused CPU kernels once for this machine into {out_dir} ...", file=sys.stderr)
    log.info("%s", " ".join(cmd))
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tmp_path.unlink(missing_ok=True)
        names = ", ".join(p.name for p in _SOURCES)
        raise RuntimeError(f"compiling {names} failed:\n{proc.stderr[-2000:]}")
    os.replace(tmp_path, lib)  # atomic: concurrent runs never load a half-written library
    return lib


def _register_python_parts() -> None:
    @torch.library.register_fake("tdmpc2::ln_mish")
    def _ln_mish_fake(x, x_bias, weight, bias, p, seed):
        return x.new_empty(x.shape)

    @torch.library.register_fake("tdmpc2::ln_mish_backward")
    def _ln_mish_backward_fake(grad, x, x_bias, weight, bias, p, seed):
        gxb = weight.new_empty(weight.shape) if x_bias is not None else weight.new_empty(0)
        return x.new_empty(x.shape), weight.new_empty(weight.shape), bias.new_empty(bias.shape), gxb

    def setup_context(ctx, inputs, output):
        x, x_bias, weight, bias, p, seed = inputs
        ctx.save_for_backward(x, x_bias, weight, bias, seed)
        ctx.p = p

    def backward(ctx, grad):
        x, x_bias, weight, bias, seed = ctx.saved_tensors
        gx, gw, gb, gxb = torch.ops.tdmpc2.ln_mish_backward(grad, x, x_bias, weight, bias, ctx.p, seed)
        return gx, (gxb if x_bias is not None else None), gw, gb, None, None

    torch.library.register_autograd("tdmpc2::ln_mish", backward, setup_context=setup_context)

    @torch.library.register_fake("tdmpc2::ln_simnorm")
    def _ln_simnorm_fake(x, x_bias, weight, bias, group):
        return x.new_empty(x.shape, dtype=torch.float32)

    @torch.library.register_fake("tdmpc2::ln_simnorm_backward")
    def _ln_simnorm_backward_fake(grad, x, x_bias, weight, bias, group):
        gxb = weight.new_empty(weight.shape) if x_bias is not None else weight.new_empty(0)
        return x.new_empty(x.shape), weight.new_empty(weight.shape), bias.new_empty(bias.shape), gxb

    def setup_context_simnorm(ctx, inputs, output):
        x, x_bias, weight, bias, group = inputs
        ctx.save_for_backward(x, x_bias, weight, bias)
        ctx.group = group

    def backward_simnorm(ctx, grad):
        x, x_bias, weight, bias = ctx.saved_tensors
        gx, gw, gb, gxb = torch.ops.tdmpc2.ln_simnorm_backward(grad, x, x_bias, weight, bias, ctx.group)
        return gx, (gxb if x_bias is not None else None), gw, gb, None

    torch.library.register_autograd("tdmpc2::ln_simnorm", backward_simnorm, setup_context=setup_context_simnorm)

    @torch.library.register_fake("tdmpc2::shift_crop")
    def _shift_crop_fake(x, shifts, pad):
        return x.new_empty(x.shape)


def available() -> bool:
    """Build (first call only) and load the kernels; False, with one warning, where that is not possible."""
    with _lock:
        if "ok" not in _state:
            try:
                torch.ops.load_library(str(_build()))
                _register_python_parts()
                _state["ok"] = True
            except Exception as exc:  # no compiler, unsupported platform, ...: fall back to plain torch
                log.warning("fused_kernels: the C++ kernels are not available (%s); using plain torch ops", exc)
                _state["ok"] = False
        return bool(_state["ok"])


def vectorized() -> bool:
    """True where the kernels were built with a hand-vectorised path (AVX-512, or AVX2 + FMA). Elsewhere (older
    x86, ARM) only their portable scalar loops exist, which are correct but about 2x slower than inductor's
    generated code (BENCHMARKS.md), so ``fused_kernels=auto`` leaves them off there."""
    return available() and torch.ops.tdmpc2.vector_width() > 0


def ln_mish(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, dropout: float = 0.0,
    x_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """mish(layer_norm(dropout(x + x_bias)) * weight + bias) with one LayerNorm affine per group.

    Args:
        x: (G, R, D) pre-activations (G groups, e.g. ensemble members, or G = 1), float32 or bfloat16.
        weight, bias: (G, D) LayerNorm affine parameters (float32).
        x_bias: optional (G, D) bias of the preceding Linear, added in float32 inside the kernel (so the matmul
            can run without a bias).
        dropout: drop probability (0: none). The mask is i.i.d. Bernoulli(1 - p) from a hash of the element index
            and a seed drawn from torch's generator (so ``torch.manual_seed`` makes it reproducible), not the
            masks ``F.dropout`` would draw.
    Returns:
        (G, R, D) contiguous, in x's dtype. Inputs need contiguous rows only (e.g. the transposed output of the
        shared-input Q layer is read in place).
    """
    weight, bias = weight.float().contiguous(), bias.float().contiguous()
    if x_bias is not None:
        x_bias = x_bias.float().contiguous()
    seed = torch.randint(-(2**63), 2**63 - 1, (1,), dtype=torch.int64) if dropout > 0 else None
    if x.stride(-1) != 1:
        x = x.contiguous()
    return torch.ops.tdmpc2.ln_mish(x, x_bias, weight, bias, dropout, seed)


def ln_simnorm(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, group: int, x_bias: torch.Tensor | None = None
) -> torch.Tensor:
    """SimNorm(layer_norm(x + x_bias) * weight + bias): softmax within consecutive groups of ``group`` features.

    Args:
        x: (G, R, D) pre-activations, float32 or bfloat16, contiguous rows; D a multiple of ``group``.
        weight, bias: (G, D) LayerNorm affine parameters (float32). x_bias: optional (G, D) Linear bias.
    Returns:
        (G, R, D) contiguous float32 (LayerNorm and softmax run in float32 under autocast too).
    """
    weight, bias = weight.float().contiguous(), bias.float().contiguous()
    if x_bias is not None:
        x_bias = x_bias.float().contiguous()
    if x.stride(-1) != 1:
        x = x.contiguous()
    return torch.ops.tdmpc2.ln_simnorm(x, x_bias, weight, bias, group)


def shift_crop(x: torch.Tensor, shifts: torch.Tensor, pad: int) -> torch.Tensor:
    """Shift each image by whole pixels with replicate padding: the crop at (sy, sx) of x padded by ``pad``.

    Args:
        x: (N, C, H, W) uint8 or float32 images (no autograd: observations).
        shifts: (N, 2) int64, per image (sx, sy) in [0, 2 * pad].
    Returns:
        (N, C, H, W) contiguous, x's dtype: ``out[n, c, i, j] = x[n, c, clamp(i + sy - pad), clamp(j + sx - pad)]``,
        equal bit for bit to ``F.pad(x, (pad,) * 4, mode="replicate")`` cropped at (sy, sx).
    """
    return torch.ops.tdmpc2.shift_crop(x, shifts, pad)
