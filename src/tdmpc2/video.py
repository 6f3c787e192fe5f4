"""Writing evaluation videos (mp4 through imageio-ffmpeg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def save_video(frames: list[np.ndarray], path: Path, fps: int = 15) -> Path:
    """Write (H, W, 3) uint8 frames to an mp4 file."""
    try:
        import imageio.v2 as imageio
    except ImportError as e:
        raise ImportError("save_video=true needs imageio: pip install 'tdmpc2[video]'") from e
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [np.asarray(f) for f in frames], fps=fps)
    return path
