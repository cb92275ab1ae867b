"""Segmentation metrics from one confusion matrix over a whole evaluation set (torch, any device).

The convention (semantic-kitti-api's ``np_ioueval`` except for absent classes): ground-truth-ignore
points are dropped, every scan of the set is accumulated into one matrix, IoU = TP / (TP + FP + FN)
per class, and the mean is taken over the classes with at least one ground-truth point in the set.
A class absent from the ground truth but predicted has IoU 0 in the per-class table and stays out of
the mean; a class absent from both has no IoU (NaN here, ``null`` in JSON). semantic-kitti-api keeps
absent classes as 0 in its mean, which punishes a set for what it does not contain (SemanticPOSS has
no other_ground); spvnas counts them as 1. Never average per-scan mIoUs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


class ConfusionMatrix:
    """Accumulates ``[target, prediction]`` counts over ``num_classes``; ``ignore_index`` is skipped."""

    def __init__(self, num_classes: int, ignore_index: int = 255) -> None:
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.matrix = torch.zeros(num_classes, num_classes, dtype=torch.int64)

    def update(self, prediction: torch.Tensor, target: torch.Tensor) -> None:
        prediction, target = prediction.reshape(-1).cpu().long(), target.reshape(-1).cpu().long()
        valid = (target != self.ignore_index) & (target >= 0) & (target < self.num_classes)
        flat = target[valid] * self.num_classes + prediction[valid].clamp(0, self.num_classes - 1)
        self.matrix += torch.bincount(flat, minlength=self.num_classes ** 2).reshape(self.num_classes, -1)

    def add(self, other: ConfusionMatrix) -> None:
        self.matrix += other.matrix

    def iou(self) -> torch.Tensor:
        """Per-class IoU; NaN for a class absent from both targets and predictions."""
        m = self.matrix.double()
        tp = m.diag()
        union = m.sum(0) + m.sum(1) - tp
        return torch.where(union > 0, tp / union.clamp(min=1), torch.full_like(tp, float("nan")))

    def present(self) -> torch.Tensor:
        """Classes with at least one ground-truth point."""
        return self.matrix.sum(1) > 0

    def miou(self) -> float:
        """Mean IoU over the classes present in the ground truth (see the module docstring)."""
        iou, present = self.iou(), self.present()
        return float(iou[present].mean()) if present.any() else float("nan")

    def accuracy(self) -> float:
        total = int(self.matrix.sum())
        return float(self.matrix.diag().sum()) / total if total else float("nan")

    @property
    def points(self) -> int:
        return int(self.matrix.sum())

    def summary(self, class_names: Sequence[str]) -> dict:
        """``{"miou", "iou": {class: value or None}, "points"}`` with IoU as fractions in [0, 1]."""
        iou = self.iou().tolist()
        miou = self.miou()
        return {"miou": None if math.isnan(miou) else miou,
                "iou": {name: (None if math.isnan(v) else v) for name, v in zip(class_names, iou, strict=True)},
                "points": self.points}
