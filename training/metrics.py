"""Segmentation metrics from a confusion matrix (torch, any device)."""

from __future__ import annotations

import torch


class ConfusionMatrix:
    """Accumulates ``[target, prediction]`` counts over ``num_classes``; ``ignore_index`` is skipped."""

    def __init__(self, num_classes: int, ignore_index: int = 255) -> None:
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.matrix = torch.zeros(num_classes, num_classes, dtype=torch.int64)

    def update(self, prediction: torch.Tensor, target: torch.Tensor) -> None:
        prediction, target = prediction.reshape(-1).cpu(), target.reshape(-1).cpu()
        valid = (target != self.ignore_index) & (target >= 0) & (target < self.num_classes)
        flat = target[valid] * self.num_classes + prediction[valid]
        self.matrix += torch.bincount(flat, minlength=self.num_classes ** 2).reshape(self.num_classes, -1)

    def iou(self) -> torch.Tensor:
        """Per-class IoU; NaN for a class absent from both targets and predictions."""
        m = self.matrix.double()
        tp = m.diag()
        union = m.sum(0) + m.sum(1) - tp
        return torch.where(union > 0, tp / union.clamp(min=1), torch.full_like(tp, float("nan")))

    def miou(self) -> float:
        """Mean IoU over the classes present."""
        iou = self.iou()
        present = ~torch.isnan(iou)
        return float(iou[present].mean()) if present.any() else float("nan")

    def accuracy(self) -> float:
        total = int(self.matrix.sum())
        return float(self.matrix.diag().sum()) / total if total else float("nan")
