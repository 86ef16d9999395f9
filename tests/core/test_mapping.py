"""Mapping with known poses: the map learns a tilted textured wall; bad frames are refused."""

import numpy as np
import pytest
import torch

from nis_slam_core.config import config_from_dict
from nis_slam_core.frames import FrameError
from nis_slam_core.mapping import Mapper
from nis_slam_core.render import pixel_rays, render_rays, sample_depths


def map_cfg():
    return config_from_dict({
        "seed": 0,
        "encoding": {"log2_hashmap_size": 14},
        "mapping": {"rays": 256, "rays_per_keyframe": 512, "first_frame_iterations": 120, "iterations": 25,
                    "optimize_poses": False, "map_half_extent": 3.0},
        "render": {"far": 3.0, "n_uniform": 16, "n_surface": 8},
    })


def test_map_learns_the_wall(wall):
    CAM, make = wall
    torch.manual_seed(0)
    mapper = Mapper(map_cfg(), CAM, n_classes=2)
    for i, tx in enumerate([0.0, 0.1, -0.1]):
        mapper.add_keyframe(make(i, tx))
        mapper.optimize()
    held_out = make(9, 0.05)
    v, u = np.mgrid[2:CAM.height:5, 2:CAM.width:5].reshape(2, -1)
    ut, vt = torch.tensor(u, dtype=torch.float32), torch.tensor(v, dtype=torch.float32)
    rays = pixel_rays(torch.tensor(held_out.pose, dtype=torch.float32), ut, vt, CAM)
    gt = torch.tensor(held_out.depth[v, u])
    r = mapper.cfg.render
    with torch.no_grad():
        z = sample_depths(gt, r.n_uniform, r.n_surface, r.near, r.far, r.surface_range, perturb=False)
        res = render_rays(mapper.model, rays, z, r.delta)
    err = (res.depth - gt).abs()
    assert float(err.median()) < 0.01, float(err.median())
    labels = torch.tensor(held_out.sem_prob[v, u].argmax(-1))
    assert float((res.sem_prob.argmax(-1) == labels).float().mean()) > 0.9
    # the SDF is positive in front of the wall and crosses zero at it
    p_front = torch.tensor([[0.0, 0.0, 1.2]])
    p_wall = torch.tensor([[0.0, 0.0, 1.5]])
    with torch.no_grad():
        assert float(mapper.model.sdf(p_front)) > 0.5
        assert abs(float(mapper.model.sdf(p_wall))) < 0.3
    assert mapper.version == 4
    box = mapper.mesh_bounds()
    assert np.all(box[0] < [-0.5, -0.5, 1.35]) and np.all(box[1] > [0.5, 0.5, 1.6])


def test_bad_frames_are_refused_and_never_poison_the_map(wall):
    CAM, make = wall
    mapper = Mapper(config_from_dict({"encoding": {"log2_hashmap_size": 12}, "mapping": {"rays": 128, "first_frame_iterations": 5}}), CAM, 2)
    frame = make(0, 0.0)
    frame.depth[:10] = np.nan
    frame.depth[10:20] = np.inf
    frame.depth[20:25] = -1.0
    mapper.add_keyframe(frame)
    assert all(torch.all(torch.isfinite(p)) for p in mapper.model.parameters())
    empty = make(1, 0.0)
    empty.depth[:] = 0.0
    with pytest.raises(FrameError, match="no valid depth"):
        mapper.add_keyframe(empty)
    small = make(2, 0.0)
    small.color = small.color[:10]
    with pytest.raises(FrameError, match="colour shape"):
        mapper.add_keyframe(small)
    bad_pose = make(3, 0.0)
    bad_pose.pose[0, 0] = np.nan
    with pytest.raises(FrameError, match="pose"):
        mapper.add_keyframe(bad_pose)
    bad_sem = make(4, 0.0)
    bad_sem.sem_prob = bad_sem.sem_prob[..., :1]
    with pytest.raises(FrameError, match="sem_prob"):
        mapper.add_keyframe(bad_sem)
    assert len(mapper.frame_indices) == 1
