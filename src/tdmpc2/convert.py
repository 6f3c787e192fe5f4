"""Import checkpoints of the official implementation (nicklashansen/tdmpc2) into our module names (spec §3).

Both official formats are handled:
* current (since Oct 2024): ``_Qs.params.<layer>.<name>``, ``_detach_Qs_params.*``, ``_target_Qs_params.*``,
  plus non-tensor ``__batch_size`` / ``__device`` entries and int64 ``log_std_*`` buffers;
* old (the released Oct 2023 checkpoints): flat ``_Qs.params.N`` / ``_target_Qs.params.N`` with N = 0..9,
  layer N // 4 and name ``(weight, bias, ln.weight, ln.bias)[N % 4]``.
"""

from __future__ import annotations

import re
from typing import Any

import torch

_MODULES = {
    "_encoder.state.": "encoder.",
    "_encoder.rgb.": "encoder.",
    "_dynamics.": "dynamics.",
    "_reward.": "reward.",
    "_termination.": "termination.",
    "_pi.": "pi_net.",
    "_task_emb.": "task_emb.",
}
_FLAT_NAMES = ("weight", "bias", "ln.weight", "ln.bias")


def is_official(state: dict[Any, Any]) -> bool:
    return any(isinstance(k, str) and k.startswith(("_encoder.", "_Qs.")) for k in state)


def convert_official(ckpt: object) -> dict[str, torch.Tensor]:
    """Map an official checkpoint (``{"model": state_dict}`` or a bare state dict) to our state-dict keys."""
    state = ckpt.get("model", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(state, dict) or not is_official(state):
        raise ValueError("not a tdmpc2 checkpoint: expected our format or an official {'model': state_dict}")
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        if not isinstance(value, torch.Tensor) or key in ("log_std_min", "log_std_dif"):
            continue  # __batch_size / __device entries and int buffers derived from the config
        if key.startswith("_detach_Qs_params."):
            continue  # shares storage with the online Qs
        if key == "_action_masks":
            out["action_masks"] = value.float()
            continue
        m = re.fullmatch(r"_(target_)?Qs(?:_params|\.params)\.(\d+)\.(.+)", key)
        if m:
            out[f"{'target_' if m[1] else ''}Qs.layers.{m[2]}.{m[3]}"] = value
            continue
        m = re.fullmatch(r"_(target_)?Qs\.params\.(\d+)", key)
        if m:  # old flat ParameterList format
            n = int(m[2])
            out[f"{'target_' if m[1] else ''}Qs.layers.{n // 4}.{_FLAT_NAMES[n % 4]}"] = value
            continue
        for src, dst in _MODULES.items():
            if key.startswith(src):
                out[dst + key[len(src):]] = value
                break
        else:
            raise ValueError(f"unrecognised key in official checkpoint: {key}")
    if not any(k.startswith("target_Qs.") for k in out):
        # Some official files carry no target copy; start the target from the online weights.
        out.update({"target_" + k: v.clone() for k, v in list(out.items()) if k.startswith("Qs.")})
    return out
