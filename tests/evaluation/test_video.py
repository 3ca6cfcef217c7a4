"""A rollout GIF has one frame per shown control step, the cameras beside both pads, the push drawn."""

import numpy as np
from PIL import Image, ImageSequence

from unitac_jax.evaluation.video import PUSH_RGB, frame_count, write_gif


def test_gif_has_the_right_frames_and_marks_the_push(tmp_path):
    steps, stride = 20, 3
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (steps, 2, 16, 16, 3), dtype=np.uint8)
    tactile = np.zeros((steps, 2, 8, 8, 3), np.float32)
    tactile[:, 0, 2:5, 2:5, 0] = np.linspace(0, 1.5, steps)[:, None, None]  # the left pad presses harder over time
    perturbed = np.zeros(steps, bool)
    perturbed[9:13] = True
    path = write_gif(str(tmp_path / "ep.gif"), images, tactile, perturbed, stride=stride, title="unitac clean ep 0")
    with Image.open(path) as gif:
        frames = [f.convert("RGB").copy() for f in ImageSequence.Iterator(gif)]
        assert gif.info["duration"] == 100  # 3 control steps at 30 Hz
    assert len(frames) == frame_count(steps, stride) == 7
    w, h = frames[0].size
    assert w >= 4 * 128 and h > 128  # four panels (two cameras, two pads) drawn 128 px tall, a title banner
    shown = list(range(0, steps, stride))
    for f, t in zip(frames, shown):
        corner = np.asarray(f)[-1, 0]
        assert (tuple(corner) == PUSH_RGB) == bool(perturbed[t]), t  # the red frame exactly while pushed
    # the left pad's field brightens as it presses harder; the right pad stays dark
    left = lambda f: np.asarray(f)[14:, 2 * (128 + 2) : 3 * (128 + 2) - 2].astype(float).mean()
    right = lambda f: np.asarray(f)[14:-3, 3 * (128 + 2) : 4 * (128 + 2) - 2 - 3].astype(float).mean()
    assert left(frames[-1]) > left(frames[1]) > 0 and right(frames[-1]) == 0.0
