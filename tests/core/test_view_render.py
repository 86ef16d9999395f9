"""Novel-view rendering of a map with a known SDF: depth, colour, labels, tiles, the CLI.

The test map is a real ``ImplicitMap`` whose parameters are set so that its SDF is exactly a
plane (see :func:`plane_map`), so every rendered pixel has an analytic answer.
"""

import math

import cv2
import numpy as np
import pytest
import torch

from nis_slam_core.cli import main
from nis_slam_core.config import config_from_dict
from nis_slam_core.eval.ate import Trajectory, write_tum_trajectory
from nis_slam_core.geometry import Intrinsics, look_at_pose
from nis_slam_core.model import ImplicitMap, save_checkpoint
from nis_slam_core.render import pixel_rays
from nis_slam_core.view_render import IGNORE_LABEL, ViewRenderOptions, render_pixels, render_view, sheet_rows, surface_search

CAM = Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)
TINY = {"encoding": {"log2_hashmap_size": 10, "n_levels": 2}, "render": {"far": 6.0}}
HALF = 300.0  # map box half extent: PE coordinates stay in the near-linear part of cos(pi x)
OFFSET = 10.0  # keeps the ReLUs active (|p| < OFFSET metres)


def plane_map(normal, point, n_classes: int = 2, sharpness: float = 20.0) -> ImplicitMap:
    """A map with SDF ``normal . (point - p) / truncation`` (positive on the side the normal
    points away from), colour ``sigmoid(2 p)`` and class 1 where ``x > 0`` (logits
    ``+-sharpness * x``). Grid features are zero; the lowest PE cosine of each axis is, in the
    map box of half size ``HALF``, linear in the coordinate to 1e-5 relative."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    p0 = np.asarray(point, np.float64)
    cfg = config_from_dict(TINY)
    m = ImplicitMap(cfg, [[-HALF] * 3, [HALF] * 3], n_classes)
    tr = cfg.model.truncation
    nf, g = cfg.encoding.n_frequencies, m.grid.out_dim
    with torch.no_grad():
        for p in m.parameters():
            p.zero_()
        for j in range(3):  # hidden_j = p_j + OFFSET, since cos(pi (p / 2 HALF + 1/2)) ~ -pi p / 2 HALF
            m.geo[0].weight[j, j * 2 * nf + 1] = -2 * HALF / math.pi
            m.geo[0].bias[j] = OFFSET
            m.geo[2].weight[0, j] = -n[j] / tr
            m.geo[2].weight[1 + j, j] = 1.0  # latent_j = p_j
            m.geo[2].bias[1 + j] = -OFFSET
            m.color[0].weight[j, g + j] = 1.0
            m.color[0].bias[j] = OFFSET
            m.color[2].weight[j, j] = 2.0
            m.color[2].bias[j] = -2 * OFFSET
        m.geo[2].bias[0] = (n @ p0 + OFFSET * n.sum()) / tr
        m.semantic[0].weight[0, 6 * nf] = 1.0  # latent_0 = x
        m.semantic[0].bias[0] = OFFSET
        m.semantic[2].weight[1, 0], m.semantic[2].bias[1] = sharpness, -sharpness * OFFSET
        m.semantic[2].weight[0, 0], m.semantic[2].bias[0] = -sharpness, sharpness * OFFSET
    return m


def plane_hits(pose, camera, normal, point):
    """Analytic depth [H,W] (0 = no hit within far) and world hit points [H,W,3]."""
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    d = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1) @ pose[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (n @ (np.asarray(point) - pose[:3, 3])) / (d @ n)
    ok = np.isfinite(t) & (t > 0.1) & (t < 6.0)
    return np.where(ok, t, 0.0), pose[:3, 3] + np.where(ok, t, 0.0)[..., None] * d


WALL_N, WALL_P = (0.2, 0.0, 1.0), (0.0, 0.0, 2.0)  # a tilted wall about 2 m in front


@pytest.fixture(scope="module")
def wall_map():
    torch.set_num_threads(1)
    return plane_map(WALL_N, WALL_P)


def held_out_pose():
    return look_at_pose(np.array([0.3, -0.2, 0.1]), np.array([0.1, 0.1, 2.0]), up=(0.0, -1.0, 0.0))


def test_the_plane_map_is_the_plane(wall_map):
    p = torch.tensor([[0.0, 0.0, 2.0], [0.5, 0.3, 1.9], [-1.0, 0.5, 2.5]])
    n = torch.tensor(WALL_N) / torch.linalg.norm(torch.tensor(WALL_N))
    expect = ((torch.tensor(WALL_P) - p) @ n) / wall_map.cfg.model.truncation
    with torch.no_grad():
        assert torch.allclose(wall_map.sdf(p), expect, atol=2e-3)


@pytest.mark.parametrize("prepass", [1, 4])
def test_depth_colour_labels_at_a_held_out_pose(wall_map, prepass):
    pose = held_out_pose()
    gt, points = plane_hits(pose, CAM, WALL_N, WALL_P)
    assert np.all(gt > 0)
    view = render_view(wall_map, pose, CAM, ViewRenderOptions(prepass=prepass))
    assert view.hit.all()
    assert view.depth.shape == (60, 80) and view.depth.dtype == np.float32
    assert np.abs(view.depth - gt).max() < 1e-3  # metres
    assert np.abs(view.color - 1 / (1 + np.exp(-2 * points))).max() < 0.01
    far_from_edge = np.abs(points[..., 0]) > 0.02
    assert np.array_equal(view.labels[far_from_edge], (points[..., 0] > 0).astype(np.int64)[far_from_edge])
    assert view.labels.min() >= 0 and view.labels.max() == 1
    assert np.all((view.confidence >= 0.5) & (view.confidence <= 1.0))


def test_rays_without_a_surface_are_background(wall_map):
    # looking along +x, parallel to the wall's tilt: the upper rows look away from the wall
    pose = look_at_pose(np.array([0.0, 0.0, 0.5]), np.array([3.0, 0.0, 1.4]), up=(0.0, -1.0, 0.0))
    gt, _ = plane_hits(pose, CAM, WALL_N, WALL_P)
    opts = ViewRenderOptions(background=(0.2, 0.4, 0.6), far=6.0)
    view = render_view(wall_map, pose, CAM, opts)
    assert 0.1 < view.hit.mean() < 0.9
    assert np.array_equal(view.hit, gt > 0)
    miss = ~view.hit
    assert np.all(view.depth[miss] == 0) and np.all(view.labels[miss] == IGNORE_LABEL)
    assert np.all(view.confidence[miss] == 0)
    assert np.allclose(view.color[miss], [0.2, 0.4, 0.6])
    assert np.abs(view.depth[~miss] - gt[~miss]).max() < 2e-3
    depth_only = render_view(wall_map, pose, CAM, ViewRenderOptions(color=False, semantics=False, far=6.0))
    assert depth_only.color is None and depth_only.labels is None and depth_only.confidence is None
    assert np.allclose(depth_only.depth, view.depth, atol=1e-6)


def test_tiles_give_the_same_image_and_bound_the_batch(wall_map):
    pose = held_out_pose()
    one = render_view(wall_map, pose, CAM, ViewRenderOptions(tile_pixels=CAM.width * CAM.height, segment=8, n_fine=6))
    sizes = []  # points decoded per call: every decode goes through the lattice encoding
    hook = wall_map.grid.register_forward_hook(lambda mod, inp, out: sizes.append(inp[0].shape[0]))
    try:
        tiled = render_view(wall_map, pose, CAM, ViewRenderOptions(tile_pixels=97, segment=8, n_fine=6))
    finally:
        hook.remove()
    assert max(sizes) <= 97 * 8
    for name in ("hit", "labels"):
        assert np.array_equal(getattr(one, name), getattr(tiled, name)), name
    for name in ("depth", "color", "confidence"):  # batched matmuls may round the last bit differently
        assert np.abs(getattr(one, name) - getattr(tiled, name)).max() <= 1e-6, name


def test_coarse_steps_never_jump_the_negative_band():
    """A truncated SDF that is +1 again behind its thin negative band (unobserved space) is
    still found on every ray, for steps just below the truncation distance."""

    class Banded(ImplicitMap):
        def sdf(self, points):
            s = (2.0 - points[:, 2]) / self.cfg.model.truncation
            return torch.where(s < -1, torch.ones_like(s), s.clamp(max=1))

    m = Banded(config_from_dict(TINY), [[-5, -5, -1], [5, 5, 5]], 2)
    v, u = np.mgrid[0:CAM.height:3, 0:CAM.width:3].reshape(2, -1)
    rays = pixel_rays(torch.eye(4), torch.tensor(u, dtype=torch.float32), torch.tensor(v, dtype=torch.float32), CAM)
    n = len(u)
    start = 0.1 + 0.05 * torch.rand(n, generator=torch.Generator().manual_seed(0))  # every phase of the step
    hit, depth = surface_search(m, rays, start, torch.full((n,), 6.0), step=0.95 * m.cfg.model.truncation)
    assert hit.all() and float((depth - 2.0).abs().max()) < 1e-4
    hit, _ = surface_search(m, rays, start, torch.full((n,), 6.0), step=2.5 * m.cfg.model.truncation)
    assert not hit.all()  # the check can fail: steps over twice the band width miss it


def test_floaters_are_stepped_over():
    """A shallow negative dip in free space (an under-fitted "floater") 1 m in front of the wall
    is skipped when the SDF behind it is not clearly negative; a ray that sees only the dip
    keeps it."""

    class Floater(ImplicitMap):
        def sdf(self, points):
            z = points[:, 2]
            s = ((2.0 - z) / self.cfg.model.truncation).clamp(max=1)
            return s - 1.3 * torch.exp(-(((z - 1.0) / 0.01) ** 2))  # dips to -0.3 around z = 1 m

    m = Floater(config_from_dict(TINY), [[-5, -5, -1], [5, 5, 5]], 2)
    n = 50
    rays = pixel_rays(torch.eye(4), torch.linspace(0, 79, n), torch.linspace(0, 59, n), CAM)
    start, end = torch.full((n,), 0.1), torch.full((n,), 6.0)
    hit, depth = surface_search(m, rays, start, end, step=0.02, confirm=1.0)
    assert hit.all() and float((depth - 2.0).abs().max()) < 1e-3
    hit, depth = surface_search(m, rays, start, end, step=0.02, confirm=0.0)
    assert hit.all() and float((depth - 1.0).abs().max()) < 0.01  # without the check: the floater
    hit, depth = surface_search(m, rays, start, torch.full((n,), 1.5), step=0.02, confirm=1.0)
    assert hit.all() and float((depth - 1.0).abs().max()) < 0.01  # nothing behind it: keep the dip


def test_pixels_and_bad_input(wall_map):
    pose = held_out_pose()
    gt, _ = plane_hits(pose, CAM, WALL_N, WALL_P)
    u, v = np.array([0, 40, 79]), np.array([0, 30, 59])
    px = render_pixels(wall_map, pose, CAM, u, v, ViewRenderOptions(color=False, semantics=False))
    assert np.abs(px.depth - gt[v, u]).max() < 1e-3
    empty = render_pixels(wall_map, pose, CAM, np.zeros(0), np.zeros(0))
    assert empty.depth.shape == (0,) and empty.color.shape == (0, 3)
    bad = pose.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="pose"):
        render_view(wall_map, bad, CAM)
    with pytest.raises(ValueError, match="n_fine"):
        ViewRenderOptions(n_fine=1)
    with pytest.raises(ValueError, match="far > near"):
        render_view(wall_map, pose, CAM, ViewRenderOptions(near=3.0, far=2.0))


def test_cli_render_writes_every_file(wall_map, tmp_path):
    ckpt = tmp_path / "map.npz"
    save_checkpoint(ckpt, wall_map, 1, extra={"classes": ["left", "right"],
                                              "intrinsics": [CAM.fx, CAM.fy, CAM.cx, CAM.cy, CAM.width, CAM.height]})
    poses = np.stack([held_out_pose(), look_at_pose(np.array([-0.3, 0.1, 0.0]), np.array([0.0, 0.0, 2.0]), up=(0, -1, 0))])
    write_tum_trajectory(tmp_path / "poses.txt", Trajectory(np.array([0.0, 0.1]), poses))
    out = tmp_path / "views"
    assert main(["render", str(ckpt), "--poses", str(tmp_path / "poses.txt"), "--out", str(out), "--tile", "500"]) == 0
    for i, pose in enumerate(poses):
        gt, points = plane_hits(pose, CAM, WALL_N, WALL_P)
        depth = cv2.imread(str(out / f"depth_{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (60, 80)
        assert np.abs(depth.astype(np.float64) - gt * 1000).max() <= 1.5  # millimetres
        labels = cv2.imread(str(out / f"labels_{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert labels.dtype == np.uint8 and set(np.unique(labels)) <= {0, 1}
        sure = np.abs(points[..., 0]) > 0.02
        assert np.array_equal(labels[sure], (points[..., 0] > 0)[sure].astype(np.uint8))
        conf = cv2.imread(str(out / f"confidence_{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert conf.dtype == np.uint8 and conf.shape == (60, 80) and conf.min() >= 127
        color = cv2.imread(str(out / f"color_{i:06d}.png"), cv2.IMREAD_COLOR)[..., ::-1]
        expect = 255 / (1 + np.exp(-2 * points))
        assert np.abs(color - expect).max() <= 4
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet.shape == (2 * 180, 4 * 240, 3)  # a row of 4 panels per view, 80x60 scaled to 240x180
    assert sheet_rows(2) == [0, 1] and len(sheet_rows(1000)) == 16 and sheet_rows(1000)[-1] == 999
    # another size: the stored intrinsics are rescaled
    assert main(["render", str(ckpt), "--poses", str(tmp_path / "poses.txt"), "--out", str(tmp_path / "big"),
                 "--size", "40x30"]) == 0
    small = cv2.imread(str(tmp_path / "big" / "depth_000000.png"), cv2.IMREAD_UNCHANGED)
    gt, _ = plane_hits(poses[0], CAM.resized(40, 30), WALL_N, WALL_P)
    assert small.shape == (30, 40) and np.abs(small - gt * 1000).max() <= 1.5
    # no stored intrinsics and none given: a clear error (exit 2), nothing rendered
    save_checkpoint(tmp_path / "bare.npz", wall_map, 1)
    assert main(["render", str(tmp_path / "bare.npz"), "--poses", str(tmp_path / "poses.txt"),
                 "--out", str(tmp_path / "none")]) == 2
    assert main(["render", str(tmp_path / "bare.npz"), "--poses", str(tmp_path / "poses.txt"),
                 "--out", str(tmp_path / "given"), "--intrinsics", "60,60,39.5,29.5", "--size", "80x60"]) == 0
