"""Datasets of labelled echo cochleograms, built from simulated scenes."""

from .build import DatasetConfig, build_dataset, label_echoes, load_dataset
from .merge import merge_datasets

__all__ = ["DatasetConfig", "build_dataset", "label_echoes", "load_dataset", "merge_datasets"]
