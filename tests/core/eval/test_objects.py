import numpy as np
import pytest
import torch
import trimesh

from nis_slam_core.eval.objects import (
    evaluate_objects,
    evaluate_objects_by_id,
    gt_objects_from_face_labels,
    match_objects,
)
from nis_slam_core.mesh import ObjectMesh, SemanticMesh, extract_mesh, split_objects

torch.set_num_threads(1)

CHAIR, TABLE, LAMP, FLOOR = 1, 2, 3, 0


def box(centre, size=0.4):
    transform = trimesh.transformations.translation_matrix(centre)
    return trimesh.creation.box(extents=[size] * 3, transform=transform)


def test_by_id_identical_offset_and_missing():
    a, b, c = box([0, 0, 0]), box([1, 0, 0]), box([2, 0, 0])
    b_shift = b.copy()
    b_shift.apply_translation([0, 0, 0.01])
    res = evaluate_objects_by_id({"a": a, "b": b_shift}, {"a": a, "b": b, "c": c}, num_points=5000)
    assert res.per_object["a"].accuracy == 0.0 and res.per_object["a"].completion_ratio == 1.0
    # Moving a box by 1 cm: every point of the moved box is within 1 cm of the original.
    assert 0.0 < res.per_object["b"].accuracy <= 0.01 + 1e-9
    assert res.accuracy == pytest.approx(res.per_object["b"].accuracy / 2)
    assert res.completion_ratio == 1.0
    assert res.missing == ("c",) and res.unmatched == ()
    rep = res.as_report()
    assert rep["num_objects"] == 2 and rep["num_missing"] == 1
    with pytest.raises(ValueError, match="no ground-truth object"):
        evaluate_objects_by_id({}, {"a": a})


def _gt_scene():
    """Floor + two chairs + a table, one mesh with per-face classes."""
    parts = [(box([0, 0, -0.3], 3.0), FLOOR), (box([-0.6, 0, 1.7]), CHAIR),
             (box([0.6, 0, 1.7]), CHAIR), (box([0, 0.7, 1.7], 0.3), TABLE)]
    verts, faces, labels, off = [], [], [], 0
    for m, cls in parts:
        verts.append(m.vertices)
        faces.append(m.faces + off)
        labels.append(np.full(len(m.faces), cls))
        off += len(m.vertices)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(labels)


def test_gt_objects_from_face_labels_splits_components():
    verts, faces, labels = _gt_scene()
    objs = gt_objects_from_face_labels(verts, faces, labels, ignore_labels=(FLOOR,))
    assert sorted(o.class_id for o in objs) == [CHAIR, CHAIR, TABLE]
    centres = sorted(tuple(np.round(o.vertices.mean(0), 3)) for o in objs if o.class_id == CHAIR)
    assert centres == [(-0.6, 0.0, 1.7), (0.6, 0.0, 1.7)]
    assert all(o.mesh.num_faces == 12 for o in objs)
    assert all(np.all(o.mesh.labels == o.class_id) for o in objs)
    assert len(gt_objects_from_face_labels(verts, faces, labels)) == 4
    assert len(gt_objects_from_face_labels(verts, faces, labels, min_faces=13)) == 0


def _reconstruction():
    """Extract the GT scene's objects from an analytic SDF (boxes) with per-vertex classes,
    plus a spurious lamp that is not in the ground truth."""
    centres = torch.tensor([[-0.6, 0, 1.7], [0.6, 0, 1.7], [0, 0.7, 1.7], [0, -0.8, 1.7]])
    halves = torch.tensor([0.2, 0.2, 0.15, 0.1])
    classes = torch.tensor([CHAIR, CHAIR, TABLE, LAMP])

    def box_sdfs(p):
        q = (p[:, None, :] - centres[None]).abs() - halves[None, :, None]
        return q.clamp(min=0).norm(dim=-1) + q.max(dim=-1).values.clamp(max=0)

    bounds = np.array([[-1.0, -1.1, 1.3], [1.0, 1.1, 2.1]])
    return extract_mesh(lambda p: box_sdfs(p).min(dim=1).values, bounds, voxel_size=0.02,
                        label_fn=lambda p: classes[box_sdfs(p).argmin(dim=1)])


def test_evaluate_objects_end_to_end():
    verts, faces, labels = _gt_scene()
    gt = gt_objects_from_face_labels(verts, faces, labels, ignore_labels=(FLOOR,))
    rec = split_objects(_reconstruction(), min_faces=20)
    assert sorted(o.class_id for o in rec) == [CHAIR, CHAIR, TABLE, LAMP]
    res = evaluate_objects(rec, gt, num_points=5000)
    assert len(res.per_object) == 3 and res.missing == ()
    lamp = [i for i, o in enumerate(rec) if o.class_id == LAMP]
    assert res.unmatched == tuple(lamp)
    # Marching cubes on a 2 cm grid rounds box edges a little: errors well under 1 cm.
    assert res.accuracy < 0.01 and res.completion < 0.01
    assert res.completion_ratio > 0.99
    # Dropping one reconstructed chair makes its GT chair missing.
    chairs = [i for i, o in enumerate(rec) if o.class_id == CHAIR]
    res2 = evaluate_objects([o for i, o in enumerate(rec) if i != chairs[0]], gt, num_points=5000)
    assert len(res2.missing) == 1 and len(res2.per_object) == 2


def test_match_objects_class_and_distance():
    gt = [ObjectMesh(CHAIR, SemanticMesh(box([0, 0, 0]).vertices, box([0, 0, 0]).faces)),
          ObjectMesh(CHAIR, SemanticMesh(box([2, 0, 0]).vertices, box([2, 0, 0]).faces))]
    near_second = box([2.03, 0, 0])
    far = box([5, 0, 0])
    rec = [ObjectMesh(CHAIR, SemanticMesh(near_second.vertices, near_second.faces)),
           ObjectMesh(TABLE, SemanticMesh(near_second.vertices, near_second.faces)),
           ObjectMesh(CHAIR, SemanticMesh(far.vertices, far.faces))]
    assert match_objects(rec, gt, num_points=2000) == {1: [0]}
    # Two pieces of one object are merged for evaluation.
    half = box([2.0, 0, 0.1], 0.2)
    rec.append(ObjectMesh(CHAIR, SemanticMesh(half.vertices, half.faces)))
    assert match_objects(rec, gt, num_points=2000) == {1: [0, 3]}
