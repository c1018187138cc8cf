"""Hand-made model inputs shaped like the synthetic world: a few map elements, a LiDAR
sweep that shows them, and seven ring cameras with AV2-like mounting and intrinsics."""

from __future__ import annotations

import math

import numpy as np
import torch

from m3tr.constants import CLASS_INDEX
from m3tr.geometry import resample_polyline

#: (yaw_deg, x_m, y_m) of the seven AV2 ring cameras in the ego frame (rounded AV2 values).
RING_CAMERAS = [(0.0, 1.63, 0.0), (45.0, 1.55, 0.2), (-45.0, 1.55, -0.2), (153.0, 1.09, 0.13),
                (-153.0, 1.10, -0.13), (99.0, 1.31, 0.28), (-99.0, 1.31, -0.28)]
CAMERA_HEIGHT_M = 1.4
#: LiDAR intensity (0..255 as in AV2) of each class's paint in the hand-made sweep.
CLASS_INTENSITY = {"divider_dashed": 90.0, "divider_solid": 140.0, "boundary": 190.0, "centerline": 240.0, "ped_crossing": 40.0}


def ego_from_camera(yaw_deg: float, x_m: float, y_m: float, z_m: float = CAMERA_HEIGHT_M) -> np.ndarray:
    """4x4 pose of an OpenCV camera (x right, y down, z forward) looking along ``yaw`` in the ego frame."""
    yaw = math.radians(yaw_deg)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, fwd], axis=1)
    pose[:3, 3] = (x_m, y_m, z_m)
    return pose


def camera_inputs(batch: int = 1, height: int = 200, width: int = 320, seed: int = 0) -> dict:
    """Images (B, 7, 3, H, W) in [0, 1] + intrinsics and ego_from_camera like AV2's ring cameras."""
    g = torch.Generator().manual_seed(seed)
    f = 1686.0 * width / 2048.0
    k = torch.tensor([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    poses = torch.tensor(np.stack([ego_from_camera(*c) for c in RING_CAMERAS]), dtype=torch.float32)
    n = len(RING_CAMERAS)
    return {
        "images": torch.rand(batch, n, 3, height, width, generator=g),
        "intrinsics": k.expand(batch, n, 3, 3).clone(),
        "ego_from_camera": poses.expand(batch, n, 4, 4).clone(),
    }


def scene(index: int, num_points: int = 20, dims: int = 3) -> dict:
    """One sample: a straight-ish road with boundaries, dividers, a centerline and a crossing.

    Returns ``gt_labels (M,)``, ``gt_points (M, P, dims)`` metres, ``gt_closed (M,)`` and
    ``lidar (N, 4)``: ground returns plus returns along every element (intensity per class).
    """
    rng = np.random.default_rng(index)
    x = np.linspace(-28.0, 28.0, 57)
    bend = 0.002 * (index - 1) * x**2
    off = 0.8 * index
    elements = [
        ("boundary", np.stack([x, bend - 7.0 + off], 1), False),
        ("boundary", np.stack([x, bend + 7.0 + off], 1), False),
        ("divider_solid", np.stack([x, bend + off], 1), False),
        ("divider_dashed", np.stack([x[:30], bend[:30] + 3.5 + off], 1), False),
        ("centerline", np.stack([x, bend - 3.5 + off], 1), False),
    ]
    cx = -12.0 + 9.0 * index
    elements.append(("ped_crossing", np.array([[cx, -6.0], [cx + 4.0, -6.0], [cx + 4.0, 6.0], [cx, 6.0]]) + [0, off], True))
    labels, points, closed, lidar = [], [], [], []
    for cls, line, is_closed in elements:
        res = resample_polyline(np.concatenate([line, np.zeros((len(line), 1))], 1), num_points, closed=is_closed)
        labels.append(CLASS_INDEX[cls])
        points.append(res[:, :dims])
        closed.append(is_closed)
        dense = resample_polyline(np.concatenate([line, np.zeros((len(line), 1))], 1), 600, closed=is_closed)
        dense[:, :2] += rng.normal(0.0, 0.1, (len(dense), 2))
        lidar.append(np.concatenate([dense, np.full((len(dense), 1), CLASS_INTENSITY[cls])], 1))
    ground = np.stack([rng.uniform(-30, 30, 3000), rng.uniform(-15, 15, 3000), rng.normal(0, 0.05, 3000), np.full(3000, 5.0)], 1)
    lidar.append(ground)
    return {
        "gt_labels": torch.tensor(labels, dtype=torch.long),
        "gt_points": torch.tensor(np.stack(points), dtype=torch.float32),
        "gt_closed": torch.tensor(closed),
        "lidar": torch.tensor(np.concatenate(lidar), dtype=torch.float32),
    }


def make_batch(indices, in_prior=None, num_points: int = 20, dims: int = 3) -> dict:
    """A model-contract batch of :func:`scene` samples; ``in_prior[i]`` = bool mask per GT row."""
    scenes = [scene(i, num_points, dims) for i in indices]
    return {
        "sample_id": [f"s{i}" for i in indices],
        "scenario": ["hand_made"] * len(scenes),
        "lidar_points": [s["lidar"] for s in scenes],
        "gt_labels": [s["gt_labels"] for s in scenes],
        "gt_points": [s["gt_points"] for s in scenes],
        "gt_closed": [s["gt_closed"] for s in scenes],
        "gt_in_prior": [
            torch.zeros(len(s["gt_labels"]), dtype=torch.bool) if in_prior is None else torch.as_tensor(in_prior[k])
            for k, s in enumerate(scenes)
        ],
    }
