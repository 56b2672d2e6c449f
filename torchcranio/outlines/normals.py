"""Normals of closed 2D outlines."""

from __future__ import annotations

from typing import Any

import torch

from torchcranio._checks import check_point_set

__all__ = ["outline_normals"]


def outline_normals(points: Any) -> torch.Tensor:
    """(N, 2) unit outward normals of a closed counter-clockwise outline (N, 2).

    The normal at each point is the central-difference tangent turned clockwise.
    """
    q = check_point_set(points, "points", dims=(2,), min_points=3)
    tangent = torch.roll(q, -1, 0) - torch.roll(q, 1, 0)
    normal = torch.stack([tangent[:, 1], -tangent[:, 0]], 1)
    return normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-12)
