"""Models on cochleograms: the paper's CNN (classification, orientation, multi-task). Needs torch
for training (``pip install -e ".[train]"``); inference from the exported ONNX needs only
onnxruntime."""
