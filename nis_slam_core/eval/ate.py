"""Trajectory evaluation: TUM files, timestamp association, Horn/Umeyama alignment, ATE, RPE.

Poses are camera-to-world ``[4,4]`` float64 in metres. A TUM trajectory file has one pose per
line, ``timestamp tx ty tz qx qy qz qw`` (Hamilton quaternion, scalar last; conversions from
``nis_slam_core.geometry``); ``#`` starts a comment. ATE follows the TUM benchmark and the
paper: associate by timestamp, align the estimated positions to ground truth with Horn's
closed form (Umeyama; rotation + translation, scale only on request), then RMSE of the
position differences.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import numpy as np

from nis_slam_core.geometry import pose_to_tum, rotation_angle, tum_to_pose

log = logging.getLogger(__name__)


def to_cm(metres: float) -> float:
    """Metres -> centimetres."""
    return 100.0 * float(metres)


# --------------------------------------------------------------------------------------------
# Trajectories and files
# --------------------------------------------------------------------------------------------


@dataclass
class Trajectory:
    """timestamps float64 [N] seconds; poses float64 [N,4,4] camera-to-world, metres."""

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise ValueError(f"{len(self.timestamps)} timestamps but {len(self.poses)} poses")

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        """float64 [N,3] camera centres in the world."""
        return self.poses[:, :3, 3]


def read_tum_trajectory(path: str | os.PathLike) -> Trajectory:
    """Read a TUM trajectory file (sorted by timestamp on return).

    Lines that are empty or start with ``#`` are skipped; values may be separated by spaces,
    tabs or commas. A line without 8 numbers raises ``ValueError`` naming it; a pose with
    non-finite values or a zero quaternion is dropped and the drops are logged with a count.
    """
    stamps, rows = [], []
    dropped = 0
    with open(path) as f:
        for lineno, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.replace(",", " ").split()
            try:
                values = [float(p) for p in parts]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not numbers: {text!r}") from None
            if len(values) != 8:
                raise ValueError(f"{path}:{lineno}: expected 8 values "
                                 f"(timestamp tx ty tz qx qy qz qw), got {len(values)}")
            v = np.array(values)
            if not np.all(np.isfinite(v)) or np.linalg.norm(v[4:]) < 1e-12:
                dropped += 1
                continue
            stamps.append(v[0])
            rows.append(v[1:])
    if dropped:
        log.warning("read_tum_trajectory(%s): dropped %d poses with non-finite values or a "
                    "zero quaternion", path, dropped)
    stamps_a = np.array(stamps, dtype=np.float64)
    order = np.argsort(stamps_a, kind="stable")
    poses = tum_to_pose(np.array(rows).reshape(-1, 7))
    return Trajectory(stamps_a[order], poses[order])


def write_tum_trajectory(path: str | os.PathLike, trajectory: Trajectory) -> None:
    """Write a TUM trajectory file (``timestamp tx ty tz qx qy qz qw`` per line)."""
    if not np.all(np.isfinite(trajectory.poses)) or not np.all(np.isfinite(trajectory.timestamps)):
        raise ValueError("trajectory contains non-finite values")
    rows = pose_to_tum(trajectory.poses)
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, r in zip(trajectory.timestamps, rows):
            f.write(f"{t:.6f} " + " ".join(f"{x:.9f}" for x in r) + "\n")


def associate(timestamps_a: np.ndarray, timestamps_b: np.ndarray, max_difference: float = 0.02,
              offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matching of two timestamp lists (TUM ``associate.py``).

    Candidate pairs ``|a - (b + offset)| < max_difference`` are taken greedily from the
    smallest difference, each timestamp used at most once. Returns index arrays
    ``(ia, ib)`` (int64 [P]) sorted by ``a``.
    """
    a = np.asarray(timestamps_a, dtype=np.float64).reshape(-1)
    b = np.asarray(timestamps_b, dtype=np.float64).reshape(-1) + offset
    order_b = np.argsort(b, kind="stable")
    bs = b[order_b]
    lo = np.searchsorted(bs, a - max_difference, side="left")
    hi = np.searchsorted(bs, a + max_difference, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(len(a)), counts)
    group_start = np.cumsum(counts) - counts  # first candidate of each a in the flat list
    jb_sorted = np.repeat(lo, counts) + np.arange(counts.sum()) - np.repeat(group_start, counts)
    diff = np.abs(a[ia] - bs[jb_sorted])
    keep = diff < max_difference
    ia, jb, diff = ia[keep], order_b[jb_sorted[keep]], diff[keep]
    used_a = np.zeros(len(a), bool)
    used_b = np.zeros(len(b), bool)
    out_a, out_b = [], []
    for k in np.lexsort((jb, ia, diff)):
        i, j = ia[k], jb[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            out_a.append(i)
            out_b.append(j)
    out_a_arr = np.array(out_a, dtype=np.int64)
    out_b_arr = np.array(out_b, dtype=np.int64)
    order = np.argsort(out_a_arr, kind="stable")
    return out_a_arr[order], out_b_arr[order]


# --------------------------------------------------------------------------------------------
# Alignment and ATE
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Alignment:
    """``dst ~= scale * rotation @ src + translation``."""

    rotation: np.ndarray  # [3,3]
    translation: np.ndarray  # [3]
    scale: float = 1.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points [N,3]."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def apply_poses(self, poses: np.ndarray) -> np.ndarray:
        """Transform camera-to-world poses [N,4,4] (rotation composed, position scaled)."""
        poses = np.array(poses, dtype=np.float64).reshape(-1, 4, 4)
        out = poses.copy()
        out[:, :3, :3] = self.rotation @ poses[:, :3, :3]
        out[:, :3, 3] = self.apply(poses[:, :3, 3])
        return out

    @property
    def matrix(self) -> np.ndarray:
        """[4,4] similarity transform."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m


def align_umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares ``dst ~= s R src + t`` (Horn 1987 / Umeyama 1991, reflection-safe).

    src, dst: [N,3] corresponding points, N >= 3 and not all collinear.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise ValueError(f"src {src.shape} and dst {dst.shape} differ")
    if len(src) < 3:
        raise ValueError(f"alignment needs at least 3 point pairs, got {len(src)}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("alignment input contains non-finite values")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    if d[1] <= 1e-12 * max(d[0], 1e-300):
        raise ValueError("alignment is degenerate: the points are (nearly) collinear")
    s_fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_fix[2, 2] = -1.0
    rot = u @ s_fix @ vt
    scale = 1.0
    if with_scale:
        var_s = (xs ** 2).sum() / len(src)
        scale = float(np.trace(np.diag(d) @ s_fix) / var_s)
    trans = mu_d - scale * rot @ mu_s
    return Alignment(rot, trans, scale)


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error statistics in metres over ``num_pairs`` matched poses."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    num_pairs: int
    errors: np.ndarray  # [P] metres, per matched pose
    alignment: Alignment

    @property
    def rmse_cm(self) -> float:
        return to_cm(self.rmse)

    def as_report(self) -> dict[str, float]:
        """Plain numbers in centimetres, for JSON/printing."""
        return {"ate_rmse_cm": to_cm(self.rmse), "ate_mean_cm": to_cm(self.mean),
                "ate_median_cm": to_cm(self.median), "ate_std_cm": to_cm(self.std),
                "ate_min_cm": to_cm(self.min), "ate_max_cm": to_cm(self.max),
                "num_pairs": float(self.num_pairs)}


def ate_from_positions(est: np.ndarray, gt: np.ndarray, *, align: bool = True,
                       with_scale: bool = False) -> AteResult:
    """ATE of corresponding positions est, gt [N,3] metres (estimated aligned onto gt)."""
    est = np.asarray(est, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    if est.shape != gt.shape:
        raise ValueError(f"est {est.shape} and gt {gt.shape} differ")
    if len(est) == 0:
        raise ValueError("no poses to evaluate")
    if align:
        alignment = align_umeyama(est, gt, with_scale=with_scale)
    else:
        if not (np.all(np.isfinite(est)) and np.all(np.isfinite(gt))):
            raise ValueError("ATE input contains non-finite values")
        alignment = Alignment(np.eye(3), np.zeros(3), 1.0)
    err = np.linalg.norm(alignment.apply(est) - gt, axis=1)
    return AteResult(
        rmse=float(np.sqrt(np.mean(err ** 2))), mean=float(err.mean()),
        median=float(np.median(err)), std=float(err.std()), min=float(err.min()),
        max=float(err.max()), num_pairs=len(err), errors=err, alignment=alignment,
    )


def evaluate_ate(est: Trajectory, gt: Trajectory, *, max_difference: float = 0.02,
                 offset: float = 0.0, align: bool = True, with_scale: bool = False) -> AteResult:
    """Associate by timestamp (``associate``), then ``ate_from_positions``."""
    ia, ib = associate(est.timestamps, gt.timestamps, max_difference, offset)
    if len(ia) == 0:
        raise ValueError("no timestamps matched between the estimated and ground-truth "
                         f"trajectories (max_difference={max_difference} s)")
    return ate_from_positions(est.positions[ia], gt.positions[ib], align=align,
                              with_scale=with_scale)


# --------------------------------------------------------------------------------------------
# RPE
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over pose pairs ``delta`` frames apart.

    translation errors in metres, rotation errors in radians, [P] each.
    """

    trans_rmse: float
    trans_mean: float
    trans_median: float
    trans_max: float
    rot_rmse: float
    rot_mean: float
    rot_median: float
    rot_max: float
    num_pairs: int
    trans_errors: np.ndarray
    rot_errors: np.ndarray

    def as_report(self) -> dict[str, float]:
        """Plain numbers, translation in centimetres, rotation in degrees."""
        return {"rpe_trans_rmse_cm": to_cm(self.trans_rmse), "rpe_trans_mean_cm": to_cm(self.trans_mean),
                "rpe_rot_rmse_deg": math.degrees(self.rot_rmse),
                "rpe_rot_mean_deg": math.degrees(self.rot_mean), "num_pairs": float(self.num_pairs)}


def rpe_from_poses(est_poses: np.ndarray, gt_poses: np.ndarray, delta: int = 1) -> RpeResult:
    """RPE (TUM ``evaluate_rpe``) of corresponding poses [N,4,4]:
    ``E_i = (G_i^-1 G_{i+delta})^-1 (P_i^-1 P_{i+delta})``; independent of a global rigid
    transform, so no alignment is done."""
    est = np.asarray(est_poses, dtype=np.float64).reshape(-1, 4, 4)
    gt = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 4, 4)
    if est.shape != gt.shape:
        raise ValueError(f"est {est.shape} and gt {gt.shape} differ")
    if delta < 1:
        raise ValueError("delta must be >= 1")
    if len(est) <= delta:
        raise ValueError(f"need more than delta={delta} poses, got {len(est)}")
    if not (np.all(np.isfinite(est)) and np.all(np.isfinite(gt))):
        raise ValueError("RPE input contains non-finite values")
    rel_est = np.linalg.inv(est[:-delta]) @ est[delta:]
    rel_gt = np.linalg.inv(gt[:-delta]) @ gt[delta:]
    err = np.linalg.inv(rel_gt) @ rel_est
    t = np.linalg.norm(err[:, :3, 3], axis=1)
    r = rotation_angle(err[:, :3, :3])
    return RpeResult(
        trans_rmse=float(np.sqrt(np.mean(t ** 2))), trans_mean=float(t.mean()),
        trans_median=float(np.median(t)), trans_max=float(t.max()),
        rot_rmse=float(np.sqrt(np.mean(r ** 2))), rot_mean=float(r.mean()),
        rot_median=float(np.median(r)), rot_max=float(r.max()),
        num_pairs=len(t), trans_errors=t, rot_errors=r,
    )


def evaluate_rpe(est: Trajectory, gt: Trajectory, *, delta: int = 1,
                 max_difference: float = 0.02, offset: float = 0.0) -> RpeResult:
    """Associate by timestamp, then ``rpe_from_poses`` over matched poses ``delta`` apart."""
    ia, ib = associate(est.timestamps, gt.timestamps, max_difference, offset)
    return rpe_from_poses(est.poses[ia], gt.poses[ib], delta=delta)
