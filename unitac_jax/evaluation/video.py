"""Rollout videos: an animated GIF of one closed-loop episode, the wrist and first-person cameras beside both
pads' normal-indentation fields, with the push drawn while it acts (a red frame and "PUSH").

Pillow only (matplotlib already depends on it). The fields are drawn on one fixed scale per episode (its
largest indentation), so a frame's brightness compares with every other frame's of the same video.
"""

from __future__ import annotations

import math
import os

import numpy as np

from unitac_jax.schema import CAMERAS, CONTROL_HZ, PADS

PANEL_PX = 128  # every panel is drawn this many pixels tall (nearest-neighbour scaling keeps the pixels honest)
PUSH_RGB = (230, 40, 40)


def frame_count(steps: int, stride: int) -> int:
    """Frames of a video of `steps` control steps drawn every `stride`-th step."""
    return math.ceil(steps / stride)


def _heat(field: np.ndarray, scale: float) -> np.ndarray:
    """[H, W] indentation (mm) → [H, W, 3] uint8: black (none) through red and yellow to white (the scale)."""
    x = np.clip(field / max(scale, 1e-9), 0.0, 1.0)
    rgb = np.stack([np.clip(3 * x, 0, 1), np.clip(3 * x - 1, 0, 1), np.clip(3 * x - 2, 0, 1)], axis=-1)
    return (255 * rgb).astype(np.uint8)


def _panel(rgb: np.ndarray) -> np.ndarray:
    h, w = rgb.shape[:2]
    k = max(1, PANEL_PX // h)
    return np.repeat(np.repeat(rgb, k, axis=0), k, axis=1)


def _labelled(image, text: str):
    from PIL import ImageDraw

    ImageDraw.Draw(image).text((4, 2), text, fill=(255, 255, 255))
    return image


def episode_frames(images, tactile, perturbed=None, stride: int = 3, title: str = "") -> list:
    """PIL frames of one episode: images uint8 [T, 2, H, W, 3] (schema.CAMERAS order), tactile [T, 2, Ht, Wt, 3]
    (schema.PADS order; channel 0 the normal indentation, mm), perturbed bool [T] (a push acting)."""
    from PIL import Image

    images, tactile = np.asarray(images), np.asarray(tactile)
    if images.ndim != 5 or tactile.ndim != 5 or images.shape[0] != tactile.shape[0]:
        raise ValueError(
            f"episode_frames: images [T, 2, H, W, 3] and tactile [T, 2, Ht, Wt, 3] of one episode expected, got "
            f"{images.shape} and {tactile.shape}"
        )
    steps = images.shape[0]
    pushed = np.zeros(steps, bool) if perturbed is None else np.asarray(perturbed, bool)
    scale = float(tactile[..., 0].max())
    frames = []
    for t in range(0, steps, stride):
        panels = [_panel(images[t, c].astype(np.uint8)) for c in range(len(CAMERAS))]
        panels += [_panel(_heat(tactile[t, p, ..., 0], scale)) for p in range(len(PADS))]
        height = max(p.shape[0] for p in panels)
        row = np.concatenate([np.pad(p, ((0, height - p.shape[0]), (0, 2), (0, 0))) for p in panels], axis=1)
        if pushed[t]:
            row[:3], row[-3:], row[:, :3], row[:, -3:] = PUSH_RGB, PUSH_RGB, PUSH_RGB, PUSH_RGB
        banner = np.zeros((14,) + row.shape[1:], np.uint8)
        frame = Image.fromarray(np.concatenate([banner, row], axis=0))
        text = f"{title}  t={t / CONTROL_HZ:.1f}s" + ("  PUSH" if pushed[t] else "")
        text += f"   | {' | '.join(CAMERAS)} | pad {' | pad '.join(PADS)} (0-{scale:.2f} mm)"
        frames.append(_labelled(frame, text))
    return frames


def write_gif(path: str, images, tactile, perturbed=None, stride: int = 3, title: str = "") -> str:
    """An animated GIF of one episode at real time (every `stride`-th control step shown for stride / 30 Hz)."""
    frames = episode_frames(images, tactile, perturbed, stride, title)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    duration_ms = int(round(1000 * stride / CONTROL_HZ))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=duration_ms, loop=0, optimize=False)
    return path
