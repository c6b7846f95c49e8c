"""ONNX export of the effiscene networks (installed as ``effiscene.export``)."""
