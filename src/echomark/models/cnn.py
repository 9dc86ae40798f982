"""The paper's network: three convolutional layers (batch norm + ReLU) and two fully connected layers.

Input: cochleograms (B, 40, 106) in [0, 1]. ``task``: ``classify`` (11 logits: ten dishes and
"empty"), ``orient`` (1 value: orientation / 60 deg) or ``multitask`` (one trunk, both heads).
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import InputError
from ..schema import N_CLASSES, ORIENTATION_SCALE_DEG  # noqa: F401 (the scale documents the orient head)


class LandmarkCNN(nn.Module):
    def __init__(self, task: str = "classify", *, channels=(16, 32, 64), hidden: int = 128, dropout: float = 0.3):
        super().__init__()
        if task not in ("classify", "orient", "multitask"):
            raise InputError(f"task must be classify, orient or multitask, got {task!r}", "e.g. task=\"classify\"")
        self.task = task
        layers, c_in = [], 1
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            c_in = c
        self.trunk = nn.Sequential(*layers, nn.Flatten())
        n_flat = channels[-1] * (40 // 8) * (106 // 8)
        self.fc = nn.Sequential(nn.Linear(n_flat, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.class_head = nn.Linear(hidden, N_CLASSES) if task != "orient" else None
        self.orient_head = nn.Linear(hidden, 1) if task != "classify" else None

    def forward(self, x: torch.Tensor):
        h = self.fc(self.trunk(x.unsqueeze(1)))
        if self.task == "classify":
            return self.class_head(h)
        if self.task == "orient":
            return self.orient_head(h).squeeze(1)
        return self.class_head(h), self.orient_head(h).squeeze(1)
