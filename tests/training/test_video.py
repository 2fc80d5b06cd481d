"""`mopa_jax.training.video`: the eval videos the trainer writes (`--video-every`, on the conftest's `tiny_run`) and
the MP4 writer."""

from __future__ import annotations

import numpy as np
import pytest

from mopa_jax.training.video import write_mp4

# imageio-ffmpeg starts ffmpeg through subprocess (fork + exec), which JAX's fork hook warns about.
pytestmark = pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")


def test_the_trainer_writes_an_eval_video_every_k_evals(tiny_run, capsys):
    videos = sorted((tiny_run / "videos").glob("*.mp4")) if (tiny_run / "videos").exists() else []
    if not videos:
        pytest.skip("no eval video written (no headless OpenGL backend?)")
    assert len(videos) == 1 and videos[0].name.startswith("eval_00000040")  # the one eval, at ~400 env steps
    assert videos[0].stat().st_size > 1000


def test_write_mp4_writes_every_frame_at_its_size(tmp_path):
    """Frames in, the same number of frames of the same size out (H.264 is lossy: the colours only roughly)."""
    import imageio.v2 as imageio

    frames = [np.full((24, 32, 3), 40 * i, np.uint8) for i in range(5)]
    path = write_mp4(tmp_path / "sub" / "clip.mp4", frames, fps=5)
    assert path == tmp_path / "sub" / "clip.mp4" and path.stat().st_size > 0
    back = imageio.mimread(path, memtest=False)
    assert len(back) == 5 and back[0].shape == (24, 32, 3)
    np.testing.assert_allclose([f.mean() for f in back], [40 * i for i in range(5)], atol=8)
    with pytest.raises(ValueError, match="no frames"):
        write_mp4(tmp_path / "empty.mp4", [])
