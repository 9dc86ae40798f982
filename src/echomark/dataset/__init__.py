"""Datasets of labelled echo cochleograms, built from simulated scenes."""

from .build import DatasetConfig, build_dataset, label_echoes, load_dataset

__all__ = ["DatasetConfig", "build_dataset", "label_echoes", "load_dataset"]
