"""The paper's network: three convolutional layers (batch norm + ReLU) and two fully connected layers;
and :class:`EnsembleCNN`, several of them averaged (``echomark ensemble``).

Input: cochleograms (B, 40, 106) in [0, 1]. ``task``: ``classify`` (11 logits: ten dishes and
"empty"), ``orient`` (1 value: orientation / 60 deg) or ``multitask`` (one trunk, both heads).
With ``context=N`` the network takes each echo's context too (B, N) (direction, range, SNR:
:mod:`echomark.features.context`), through a small layer joined to the flattened trunk.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import InputError
from ..schema import COCHLEOGRAM_SHAPE, N_CLASSES, ORIENTATION_SCALE_DEG  # noqa: F401 (the scale documents the orient head)


class LandmarkCNN(nn.Module):
    def __init__(self, task: str = "classify", *, channels=(16, 32, 64), hidden: int = 128, dropout: float = 0.3,
                 context: int = 0, context_hidden: int = 32):
        super().__init__()
        if task not in ("classify", "orient", "multitask"):
            raise InputError(f"task must be classify, orient or multitask, got {task!r}", "e.g. task=\"classify\"")
        self.task = task
        layers, c_in = [], 1
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            c_in = c
        self.trunk = nn.Sequential(*layers, nn.Flatten())
        n_flat = channels[-1] * (COCHLEOGRAM_SHAPE[0] // 8) * (COCHLEOGRAM_SHAPE[1] // 8)
        self.n_context = int(context)
        self.context_net = None
        if self.n_context:
            self.context_net = nn.Sequential(nn.Linear(self.n_context, context_hidden), nn.ReLU(inplace=True))
            n_flat += context_hidden
        self.fc = nn.Sequential(nn.Linear(n_flat, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.class_head = nn.Linear(hidden, N_CLASSES) if task != "orient" else None
        self.orient_head = nn.Linear(hidden, 1) if task != "classify" else None

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None):
        h = self.trunk(x.unsqueeze(1))
        if self.context_net is not None:
            if context is None:
                raise InputError("this network takes each echo's context too", "pass context=(B, n_context)")
            h = torch.cat([h, self.context_net(context)], dim=1)
        h = self.fc(h)
        if self.task == "classify":
            return self.class_head(h)
        if self.task == "orient":
            return self.orient_head(h).squeeze(1)
        return self.class_head(h), self.orient_head(h).squeeze(1)


class EnsembleCNN(nn.Module):
    """Several :class:`LandmarkCNN` of one task averaged: the mean of their outputs (a tuple of
    means for multitask members). :mod:`echomark.models.ensemble` makes and checks them."""

    def __init__(self, members):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.task = self.members[0].task
        self.n_context = self.members[0].n_context

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None):
        outs = [m(x, context) for m in self.members]
        if self.task == "multitask":
            return tuple(torch.stack(parts).mean(0) for parts in zip(*outs))
        return torch.stack(outs).mean(0)
