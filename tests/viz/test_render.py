"""Stick-figure rendering: GIF frames and size, orientation, camera, atomic writes, CLI."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from bmocap_jax.cli.main import main
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.skeleton import topology as topo
from bmocap_jax.viz import render


@pytest.fixture(scope="module")
def walk(humanml3d_samples):
    return layout.load_joints(humanml3d_samples, "000000")


def test_gif_frames_and_size(tmp_path, walk):
    out = tmp_path / "two.gif"
    a, b = walk[:12], walk[20:29]
    path = render.render_motions(
        [a, b], out, titles=["a", "b"], caption="a person walks", stride=2, dpi=40, panel_size=2.0
    )
    assert path == out
    with Image.open(out) as im:
        assert im.format == "GIF" and im.n_frames == 6  # frames 0, 2, ..., 10 of the longer motion
        assert im.size == (2 * 2 * 40, int(round((2.0 + 0.35) * 40)))
        assert im.info["duration"] == pytest.approx(100, abs=1)  # 20 fps / stride 2 -> 10 fps
    assert sorted(p.name for p in tmp_path.iterdir()) == ["two.gif"]  # no temporary files left


def test_bad_requests_fail_clearly(tmp_path, walk, monkeypatch):
    with pytest.raises(ConfigError, match=".gif or .mp4"):
        render.render_motions([walk[:3]], tmp_path / "x.avi")
    with pytest.raises(DataError, match="expected joints"):
        render.render_motions([walk[:3, :21]], tmp_path / "x.gif")
    with pytest.raises(DataError, match="titles"):
        render.render_motions([walk[:3]], tmp_path / "x.gif", titles=["a", "b"])
    monkeypatch.setattr(render.shutil, "which", lambda name: None)
    with pytest.raises(ConfigError, match="ffmpeg"):
        render.render_motions([walk[:3]], tmp_path / "x.mp4")
    assert not list(tmp_path.iterdir())


def test_plot_coordinates_are_a_rotation_and_the_view_faces_the_body():
    m = render.to_plot(np.eye(3))
    assert np.linalg.det(m) == pytest.approx(1.0)  # not a mirror
    assert render.to_plot(np.array([0.0, 1.0, 0.0])).tolist() == [0.0, 0.0, 1.0]  # up stays up
    # The camera direction (from the view angles) points to the side a +Z-facing body faces.
    elev, azim = np.deg2rad(render.VIEW_ELEV), np.deg2rad(render.VIEW_AZIM)
    camera = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    assert camera @ render.to_plot(np.array([0.0, 0.0, 1.0])) > 0.5


def test_camera_follows_long_walks_only(walk):
    half = render.view_half_size([walk])
    assert 0.8 < half < 1.3  # 0.6 x body height
    still = render.camera_centres(walk[:2], half)
    assert np.allclose(still, still[0])
    long = walk.copy()
    long[..., 2] += np.linspace(0, 6, len(walk))[:, None]
    moving = render.camera_centres(long, half)
    assert abs(moving[-1, 1] - moving[0, 1]) > 3.0  # plot y is -z: it travels with the root


def test_plot_pose_and_png_frame(tmp_path, walk):
    ax = render.plot_pose(walk[0], title="frame 0")
    assert len([ln for ln in ax.get_lines() if ln.get_linewidth() > 2]) == 5  # five chains
    out = render.render_frame(
        [walk, walk[::-1]], tmp_path / "f.png", frame=3, dpi=30, panel_size=2.0
    )
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size == (120, 60)


def test_floor_grid_is_one_polyline_of_lines_inside_the_view():
    centre, half, step = np.array([0.1, -0.3]), 1.0, 0.25
    x, y = render._grid_lines(centre, half, step)
    breaks = np.isnan(x)
    assert (breaks == np.isnan(y)).all() and breaks[2::3].all() and len(x) % 3 == 0
    # lines at the multiples of step inside the square, in both directions
    ends = np.stack([x[~breaks], y[~breaks]], -1).reshape(-1, 2, 2)
    along_y = ends[ends[:, 0, 0] == ends[:, 1, 0]][:, 0, 0]
    np.testing.assert_allclose(along_y, np.arange(-0.75, 1.1001, 0.25), atol=1e-12)
    assert len(ends) == len(along_y) + len(np.arange(-1.25, 0.7001, 0.25))
    assert (np.abs(ends - centre) <= half + 1e-12).all()


def test_contact_sheet_rows_columns_and_titles(walk):
    fig = render.contact_sheet({"walk": walk, "back": walk[::-1]}, cols=3)
    assert len(fig.axes) == 6
    assert [ax.get_title() for ax in fig.axes] == ["walk", "", "", "back", "", ""]
    # each cell holds the five chains of its pose: the first and last frames of the clip
    chain = list(topo.KINEMATIC_CHAINS[0])
    first, last = (render.to_plot(walk[i]) for i in (0, -1))
    np.testing.assert_allclose(fig.axes[0].get_lines()[0].get_data_3d()[0], first[chain, 0])
    np.testing.assert_allclose(fig.axes[3].get_lines()[0].get_data_3d()[0], last[chain, 0])
    assert all(len(ax.get_lines()) == 5 for ax in fig.axes)


def test_render_cli_joints_and_features(tmp_path, walk, humanml3d_samples):
    np.save(tmp_path / "j.npy", walk[:10])
    feats = layout.load_features(humanml3d_samples, "012314")[:8]
    np.save(tmp_path / "f.npy", feats)
    out = tmp_path / "cli.gif"
    status = main(
        [
            "render",
            str(tmp_path / "j.npy"),
            str(tmp_path / "f.npy"),
            "--out",
            str(out),
            "--stride",
            "3",
            "--caption",
            "two clips",
            "--dpi",
            "30",
        ]
    )
    assert status == 0
    with Image.open(out) as im:
        assert im.n_frames == 4  # ceil(10 / 3)
    np.save(tmp_path / "bad.npy", np.zeros((5, 7)))
    assert main(["render", str(tmp_path / "bad.npy"), "--out", str(tmp_path / "b.gif")]) == 2
