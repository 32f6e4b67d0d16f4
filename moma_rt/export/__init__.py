"""Training and ONNX export: the only part of moma-rt that imports torch (``pip install moma-rt[train]``)."""
