"""Network building blocks: NormedLinear, SimNorm, MLPs, the fused Q ensemble and the pixel encoder.

Layer structure and initialization follow spec §2.1: NormedLinear = Linear -> Dropout (first hidden layer of the
Q-functions only) -> LayerNorm -> activation (Mish, or SimNorm for latent outputs); every Linear is initialised
with a (practically untruncated) N(0, 0.02^2) and zero bias.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import kernels


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish, x * tanh(softplus(x)).

    Eager mode uses ATen's kernel. Under ``torch.compile`` we use the algebraic identity
    tanh(log(1 + e^x)) = n / (n + 2) with n = e^x (e^x + 2), which needs one exp instead of exp, log1p and tanh; the
    fused kernel is about 3-5x faster on a CPU and equal to ATen's result within 1e-6 (tested). For x > 20 the
    ratio is 1 in float32, so clamping the exponent avoids overflow without changing the result.
    """
    if not torch.compiler.is_compiling():
        return F.mish(x)
    e = torch.exp(torch.clamp(x, max=20.0))
    n = e * (e + 2.0)
    return x * n / (n + 2.0)


class Mish(nn.Module):
    """Module form of :func:`mish`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)


class SimNorm(nn.Module):
    """Simplicial normalization (paper Eq. 4): softmax within groups of ``dim`` features. (..., L) -> (..., L)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        x = x.view(*shape[:-1], -1, self.dim)
        return F.softmax(x, dim=-1).view(shape)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"


def use_fused_kernel(x: torch.Tensor, enabled: bool) -> bool:
    """Whether a LayerNorm + Mish is computed by the fused C++ kernel (tdmpc2.kernels): only where enabled
    (``fused_kernels``), on CPU tensors. A trace-time decision on the device, never on tensor values."""
    return enabled and x.device.type == "cpu"


class NormedLinear(nn.Linear):
    """Linear -> (Dropout) -> LayerNorm -> activation. Parameter names (weight, bias, ln.weight, ln.bias) match the
    reference so that its checkpoints map one to one.

    ``fused`` (set by ``WorldModel.set_fused_kernels``): LayerNorm + Mish by the fused kernel, output in the input's
    dtype (under bf16 autocast bf16, which the next Linear would cast to anyway); LayerNorm + SimNorm by its fused
    kernel, output float32 (as the unfused layer's under autocast).
    """

    def __init__(self, in_features: int, out_features: int, dropout: float = 0.0, act: nn.Module | None = None):
        super().__init__(in_features, out_features)
        self.ln = nn.LayerNorm(out_features)
        self.act = act if act is not None else Mish()
        self.dropout = nn.Dropout(dropout) if dropout > 0 else None
        self.fused = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mish_act = isinstance(self.act, Mish)
        # SimNorm layers have no dropout (only the first Q layer does); the SimNorm kernel has none.
        if (mish_act or (isinstance(self.act, SimNorm) and self.dropout is None)) and use_fused_kernel(x, self.fused):
            # The Linear's bias is added inside the kernel: a plain matmul, no separate bias pass.
            h = F.linear(x, self.weight)
            args = (h.reshape(1, -1, h.shape[-1]), self.ln.weight.view(1, -1), self.ln.bias.view(1, -1))
            if isinstance(self.act, SimNorm):
                y = kernels.ln_simnorm(*args, self.act.dim, x_bias=self.bias.view(1, -1))
            else:
                p = self.dropout.p if self.dropout is not None and self.training else 0.0
                y = kernels.ln_mish(*args, dropout=p, x_bias=self.bias.view(1, -1))
            return y.view(h.shape)
        x = super().forward(x)
        if self.dropout is not None:
            x = self.dropout(x)
        return self.act(self.ln(x))


def mlp(
    in_dim: int, hidden: list[int], out_dim: int, act: nn.Module | None = None, dropout: float = 0.0
) -> nn.Sequential:
    """Sequence of NormedLinear layers; the last layer is NormedLinear with ``act`` if given, else a plain Linear.
    Dropout only after the first layer (spec §2.1)."""
    dims = [in_dim, *hidden]
    layers: list[nn.Module] = [
        NormedLinear(dims[i], dims[i + 1], dropout=dropout * (i == 0)) for i in range(len(dims) - 1)
    ]
    layers.append(NormedLinear(dims[-1], out_dim, act=act) if act is not None else nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


def weight_init(m: nn.Module) -> None:
    """Reference init: Linear weights trunc_normal(std=0.02) with torch's absolute [-2, 2] bounds (i.e. ~100 sigma,
    effectively untruncated, spec §8.2), zero bias; Embedding U(-0.02, 0.02)."""
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.uniform_(m.weight, -0.02, 0.02)
    elif isinstance(m, EnsembleLinear):
        m.reset_parameters()


def select_members(p: torch.Tensor, members: torch.Tensor) -> torch.Tensor:
    """``p[members]`` for a parameter p (M, ...) and indices (k,).

    (A one-hot matmul in place of the gather was tried, so that inductor would not fuse indirect loads into the
    LayerNorm kernels; a quiet A/B at model_size=5 showed no difference: planning 101 vs 104 ms, update 124 vs
    123 ms. The plain gather stays.)"""
    return p.index_select(0, members)


class EnsembleLayerNormParams(nn.Module):
    """The per-member LayerNorm affine of an :class:`EnsembleLinear`: weight and bias (num, out), named as the
    reference's (``<layer>.ln.weight``, ``<layer>.ln.bias``)."""

    def __init__(self, num: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num, out_features))
        self.bias = nn.Parameter(torch.zeros(num, out_features))


class EnsembleLinear(nn.Module):
    """``num`` independent linear layers evaluated as one batched matmul, with optional per-member LayerNorm,
    dropout (independent masks per member) and activation.

    Parameters: weight (num, out, in), bias (num, out), ln.weight / ln.bias (num, out) when normed.
    """

    def __init__(self, num: int, in_features: int, out_features: int, normed: bool = True, dropout: float = 0.0):
        super().__init__()
        self.num, self.in_features, self.out_features = num, in_features, out_features
        self.weight = nn.Parameter(torch.empty(num, out_features, in_features))
        self.bias = nn.Parameter(torch.empty(num, out_features))
        self.ln = EnsembleLayerNormParams(num, out_features) if normed else None
        self.dropout = dropout
        self.fused = False  # LayerNorm + Mish by the fused kernel (see NormedLinear)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.trunc_normal_(self.weight, std=0.02)
        nn.init.zeros_(self.bias)
        if self.ln is not None:
            nn.init.ones_(self.ln.weight)
            nn.init.zeros_(self.ln.bias)

    def forward(
        self, x: torch.Tensor, shared_input: bool, detach: bool = False, members: torch.Tensor | None = None
    ) -> torch.Tensor:
        """x: (N, in) when ``shared_input`` (same input for every member), else (M, N, in). Returns (M, N, out)
        where M = num, or len(members) when only the ensemble members ``members`` are evaluated."""
        w: torch.Tensor = self.weight
        b: torch.Tensor = self.bias
        # LayerNorm affine (g, beta), or None for the plain output layer.
        ln: tuple[torch.Tensor, torch.Tensor] | None = (self.ln.weight, self.ln.bias) if self.ln is not None else None
        if members is not None:
            w, b = select_members(w, members), select_members(b, members)
            if ln is not None:
                ln = select_members(ln[0], members), select_members(ln[1], members)
        if detach:
            w, b = w.detach(), b.detach()
            if ln is not None:
                ln = ln[0].detach(), ln[1].detach()
        num = w.shape[0]
        # With the fused kernel the bias is added inside it (plain matmuls here).
        in_kernel = ln is not None and use_fused_kernel(x, self.fused)
        if shared_input:
            # One (N, in) @ (in, num*out) matmul instead of num small ones.
            y = F.linear(x, w.reshape(-1, self.in_features), None if in_kernel else b.reshape(-1))
            y = y.view(x.shape[0], num, self.out_features).transpose(0, 1)
        elif in_kernel:
            y = torch.bmm(x, w.transpose(1, 2))
        else:
            y = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if ln is None:
            return y
        g, beta = ln
        if in_kernel:
            return kernels.ln_mish(y, g, beta, dropout=self.dropout if self.training else 0.0, x_bias=b)
        if self.dropout > 0:
            y = F.dropout(y, self.dropout, self.training)
        y = F.layer_norm(y, (self.out_features,)) * g.unsqueeze(1) + beta.unsqueeze(1)
        return mish(y)

    def extra_repr(self) -> str:
        return f"num={self.num}, in={self.in_features}, out={self.out_features}, dropout={self.dropout}"


class Ensemble(nn.Module):
    """A fused ensemble of ``num`` MLPs with identical architecture (the Q-functions). Equivalent to evaluating
    ``num`` separate ``mlp(in_dim, hidden, out_dim, dropout=dropout)`` networks (tested against a loop)."""

    def __init__(self, num: int, in_dim: int, hidden: list[int], out_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        dims = [in_dim, *hidden]
        self.num = num
        self.layers = nn.ModuleList(
            [EnsembleLinear(num, dims[i], dims[i + 1], dropout=dropout * (i == 0)) for i in range(len(dims) - 1)]
        )
        self.layers.append(EnsembleLinear(num, dims[-1], out_dim, normed=False))

    def forward(self, x: torch.Tensor, detach: bool = False, members: torch.Tensor | None = None) -> torch.Tensor:
        """x: (..., in_dim) -> (M, ..., out_dim), M = num or len(members).

        ``detach`` evaluates with detached weights, so gradients reach the input but not the ensemble (used by the
        policy loss). ``members`` evaluates only those members: the same outputs as indexing the full result,
        at a fraction of the cost when two of five Q-functions are needed.
        """
        lead = x.shape[:-1]
        h = x.reshape(-1, x.shape[-1])
        for i, layer in enumerate(self.layers):
            h = layer(h, shared_input=i == 0, detach=detach, members=members)
        return h.view(h.shape[0], *lead, h.shape[-1])


class ShiftAug(nn.Module):
    """Random shifts of up to ``pad`` pixels with replicate padding (DrQ-style augmentation).

    Implemented as an integer-offset crop of the padded image, which equals the bilinear grid-sample formulation
    at integer shifts. Like the reference it is applied on every call, acting included (spec §8.16).

    ``fused`` (set by ``WorldModel.set_fused_kernels``): on CPU the crop is the C++ row copy
    ``tdmpc2.kernels.shift_crop`` on the uint8 images (the same shifts from the same draws, the same pixels bit for
    bit; the output stays uint8 and PixelPreprocess converts it), instead of a pad and two gathers, which inductor
    turns into slow indirect loads.
    """

    def __init__(self, pad: int = 3) -> None:
        super().__init__()
        self.pad = pad
        self.fused = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) images -> (N, C, H, W) shifted images (float32; uint8 on the fused path)."""
        n, c, h, w = x.shape
        sx = torch.randint(0, 2 * self.pad + 1, (n,), device=x.device)
        sy = torch.randint(0, 2 * self.pad + 1, (n,), device=x.device)
        if use_fused_kernel(x, self.fused) and x.dtype in (torch.uint8, torch.float32) and not x.requires_grad:
            return kernels.shift_crop(x, torch.stack([sx, sy], dim=1), self.pad)
        x = F.pad(x.float(), (self.pad,) * 4, mode="replicate")
        rows = (torch.arange(h, device=x.device).unsqueeze(0) + sy.unsqueeze(1)).view(n, 1, h, 1)
        cols = (torch.arange(w, device=x.device).unsqueeze(0) + sx.unsqueeze(1)).view(n, 1, 1, w)
        x = x.gather(2, rows.expand(n, c, h, x.shape[3]))
        return x.gather(3, cols.expand(n, c, h, w))


class PixelPreprocess(nn.Module):
    """uint8 [0, 255] -> float [-0.5, 0.5]."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.float().div(255.0).sub(0.5)


def conv_encoder(in_shape: tuple[int, ...], num_channels: int, simnorm_dim: int) -> nn.Sequential:
    """Pixel encoder of the reference (spec §2.1): (C, 64, 64) uint8 -> (num_channels * 16,) SimNorm latent."""
    if tuple(in_shape[-2:]) != (64, 64):
        raise ValueError(f"the pixel encoder expects 64x64 images, got {tuple(in_shape)}")
    c = num_channels
    return nn.Sequential(
        ShiftAug(),
        PixelPreprocess(),
        nn.Conv2d(in_shape[0], c, 7, stride=2), nn.ReLU(inplace=True),
        nn.Conv2d(c, c, 5, stride=2), nn.ReLU(inplace=True),
        nn.Conv2d(c, c, 3, stride=2), nn.ReLU(inplace=True),
        nn.Conv2d(c, c, 3, stride=1),
        nn.Flatten(),
        SimNorm(simnorm_dim),
    )


def count_parameters(module: nn.Module) -> int:
    """Number of learnable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)

