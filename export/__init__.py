"""ONNX export of the effiscene networks (installed as ``effiscene.export``).

Modules (torch is needed by ``onnx_export``, ``torch_bench`` and the torch
side of ``verify``; nothing here is imported by the runtime):

- ``metadata``: file / tensor names (from ``effiscene.runtime.models``),
  ``build_metadata``, ``set_metadata``, ``read_metadata`` (``parse_hw`` /
  ``format_hw`` re-exported from :mod:`effiscene.sizes`);
- ``onnx_export``: ``wrap_network``, ``export_network`` (trace at one size,
  verify on another, write atomically), ``export_all`` (the four models, int8
  twins, ``weights.pt``, read back by
  :func:`effiscene.train.checkpoint.load_nets_and_config` like any checkpoint);
- ``verify``: ``verify_export`` and its ``TOLERANCES`` (ONNX vs torch);
- ``quantize``: ``quantize_model`` (static QDQ int8), ``calibration_frames``,
  ``restore_identity_initializers``, ``INT8_BARS``;
- ``torch_bench``: ``TorchBackend``, the torch-eager twin of the runtime's ONNX
  backend, for ``effiscene bench``'s torch rows.

Command line: ``effiscene export --ckpt CKPT -o models/ [--int8]``.
"""
