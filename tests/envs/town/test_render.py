"""Top-down frames and GIF saving."""

from __future__ import annotations

import numpy as np
from PIL import Image

from unrest.envs.town import make_expert
from unrest.envs.town.geometry import lane_quads
from unrest.envs.town.render import EGO, save_gif


def test_frames_show_the_ego_and_save_as_gif(make_env, tmp_path) -> None:
    env = make_env(town="grid", render_mode="rgb_array", route_length=(150.0, 250.0))
    obs, _ = env.reset(seed=0)
    expert = make_expert(env, seed=0)
    frames = []
    for k in range(6):
        obs, *_ = env.step(expert.act(obs))
        env.set_caption(f"u_t = {0.1 * k:.1f}")
        frames.append(env.render())
    frame = frames[-1]
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    # The ego sits in the middle of the picture, drawn in its colour.
    centre = frame[195:205, 195:205].reshape(-1, 3)
    assert (centre == np.asarray(EGO)).all(axis=1).any()
    path = save_gif(frames, tmp_path / "episode.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.n_frames == 6 and gif.size == (400, 400)


def test_no_render_mode_renders_nothing(make_env) -> None:
    env = make_env(town="grid", route_length=(150.0, 250.0))
    env.reset(seed=0)
    assert env.render() is None


def test_lane_quads_cover_each_segment_to_both_sides() -> None:
    # The paved raster and the frames draw a lane with these quads (lane_quads, one rule).
    pts = [(0.0, 0.0), (4.0, 0.0), (4.0, 0.0), (4.0, 3.0)]  # the middle segment has no length
    assert list(lane_quads(pts, 0.5)) == [
        [(0.0, 0.5), (4.0, 0.5), (4.0, -0.5), (0.0, -0.5)],
        [(3.5, 0.0), (3.5, 3.0), (4.5, 3.0), (4.5, 0.0)],
    ]
