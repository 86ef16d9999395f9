"""The photometric odometry as a Gaussian prior on the tracked pose (an information filter).

The photometric term measures the camera's motion from the last well-tracked frame (the
reference), not its pose in the map: aligning the frame's textured pixels to the reference
image gives a pose ``target`` whose error is that of the image alignment plus the
reference's own. Summed into the map fit as plain residuals, the image term is credited
with the alignment's information alone, so where both are strong the pose follows the chain
of images and the errors of the references add up frame after frame; a gate that only lets
it in where the depth is degenerate throws it away on the frames where it would help.

Treated as a measurement, the chain is weighed by its real uncertainty: the alignment's
information A [6,6] and the reference pose's information R [6,6] (what the map and texture
said about that frame) combine to (A^-1 + R^-1)^-1, what the image says about the current
pose, and that enters the map fit as the quadratic prior 1/2 e^T L e with e the twist from
``target`` to the pose. Where the map pins a direction, the reference was pinned there as
well and the image adds at most what the reference had; where the map says nothing (a wall's
slides), the prior carries the pose, with an uncertainty that grows along the chain. This is
the update of a Kalman filter whose motion model is the image alignment (as visual-inertial
and RGB-D odometry filters weigh relative measurements).

Information matrices here are over the tracker's left twist (rho metres, phi radians, world
axes, see :class:`~nis_slam_core.tracking.TrackResult`), in 1/m^2, 1/(m rad), 1/rad^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .lie import se3_log_np


def chained_information(alignment: np.ndarray, reference: np.ndarray | None) -> np.ndarray:
    """Information [6,6] about the current pose of an image alignment with information
    ``alignment`` [6,6] against a reference pose with information ``reference`` [6,6] (None:
    a reference known exactly, such as the first frame, which defines the world):
    (A^-1 + R^-1)^-1 = A - A (R + A)^-1 A, defined where A or R is singular."""
    a = np.asarray(alignment, np.float64)
    if reference is None:
        return a.copy()
    out = a - a @ np.linalg.pinv(np.asarray(reference, np.float64) + a, hermitian=True) @ a
    out = 0.5 * (out + out.T)
    w, v = np.linalg.eigh(out)
    return (v * w.clip(min=0)) @ v.T  # rounding can leave an eigenvalue a hair below zero


@dataclass
class PosePrior:
    """1/2 e^T information e with e = log(pose target^-1) [6] (the left twist from ``target``
    [4,4] camera-to-world to the pose); information [6,6] in the units of the normal equations
    it is added to."""

    target: np.ndarray
    information: np.ndarray

    def error(self, pose: np.ndarray) -> np.ndarray:
        """e [6] at camera-to-world ``pose`` [4,4]."""
        return se3_log_np(np.asarray(pose, np.float64) @ np.linalg.inv(self.target))

    def cost(self, pose: np.ndarray) -> float:
        e = self.error(pose)
        return 0.5 * float(e @ self.information @ e)

    def add_to(self, hess: np.ndarray, grad: np.ndarray, pose: np.ndarray) -> None:
        """Add the prior's Gauss-Newton terms at ``pose`` to hess [6,6] and grad [6] (in place):
        d e / d xi = identity to first order for the left update exp(xi) pose."""
        hess += self.information
        grad += self.information @ self.error(pose)
