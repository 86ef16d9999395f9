"""The sparse SDF volume gives the dense volume's mesh where faces can be and matter."""

import math

import numpy as np
import torch

from nis_slam_core.mesh import _eval_chunked, extract_mesh, grid_shape
from nis_slam_core.sparse_volume import sample_sdf_volume

VOXEL = 0.02
BOUNDS = np.array([[-0.6, -0.4, -0.4], [0.6, 0.4, 0.4]])


def spheres(*spheres):
    """Signed distance (metres) to the union of spheres ((cx, cy, cz), radius)."""
    def sdf(p: torch.Tensor) -> torch.Tensor:
        d = [torch.linalg.norm(p - torch.tensor(c, dtype=p.dtype), dim=1) - r for c, r in spheres]
        return torch.stack(d).min(dim=0).values
    return sdf


def faces(mesh) -> set:
    v = np.round(mesh.vertices.astype(np.float64) / 1e-5).astype(np.int64)
    return {tuple(sorted(map(tuple, v[f]))) for f in mesh.faces}


BAND = 1.25 * math.sqrt(3.0) * VOXEL


def test_near_the_surface_only_gives_the_dense_mesh_with_a_fraction_of_the_evaluations():
    # a ball, and one so small (around a block centre) that it separates none of its corners
    sdf = spheres(((0.0, 0.0, 0.0), 0.25), ((0.42, 0.22, 0.22), 0.8 * VOXEL))
    dense = extract_mesh(sdf, BOUNDS, voxel_size=VOXEL)
    sparse = extract_mesh(sdf, BOUNDS, voxel_size=VOXEL, band=BAND)
    assert dense.num_faces > 1000 and faces(sparse) == faces(dense)
    assert (dense.vertices[:, 0] > 0.38).any()  # the small ball has faces
    evaluated = []

    def evaluate(fn, points, grid=None):
        out = _eval_chunked(fn, points, 65536, torch.device("cpu"), grid=grid)
        evaluated.append(len(out))
        return out

    shape, voxel = grid_shape(BOUNDS, VOXEL)
    vol = sample_sdf_volume(sdf, BOUNDS[0], shape, voxel, evaluate, band=BAND)
    assert vol.evaluated == sum(evaluated) < 0.5 * np.prod(shape)


def test_keep_leaves_out_the_faces_far_from_what_matters_and_keeps_the_rest_exact():
    left, right = ((-0.3, 0.0, 0.0), 0.15), ((0.3, 0.0, 0.0), 0.15)
    both = spheres(left, right)

    def keep(points: np.ndarray) -> np.ndarray:
        return points[:, 0] < -0.05

    mesh = extract_mesh(both, BOUNDS, voxel_size=VOXEL, band=BAND, keep=keep)
    assert faces(mesh) == faces(extract_mesh(spheres(left), BOUNDS, voxel_size=VOXEL))
    assert faces(extract_mesh(both, BOUNDS, voxel_size=VOXEL, keep=keep)) == faces(mesh)  # band or not


def test_neither_is_the_dense_evaluation():
    sdf = spheres(((0.0, 0.0, 0.0), 0.2))
    shape, voxel = grid_shape(BOUNDS, VOXEL)
    vol = sample_sdf_volume(sdf, BOUNDS[0], shape, voxel,
                            lambda fn, p, grid=None: _eval_chunked(fn, p, 4096, torch.device("cpu"), grid=grid))
    assert vol.mask is None and vol.evaluated == np.prod(shape) and vol.volume.shape == shape
