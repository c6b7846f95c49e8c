"""ONNX export of the effiscene networks (installed as ``effiscene.export``).

Modules (torch is needed by ``onnx_export``, ``torch_bench`` and the torch
side of ``verify``; nothing here is imported by the runtime):

- ``metadata``: file / tensor names (from ``effiscene.runtime.models``),
  ``build_metadata``, ``set_metadata``, ``read_metadata``, ``parse_hw``;
- ``onnx_export``: ``wrap_network``, ``export_network`` (trace at one size,
  verify on another, write atomically), ``export_all`` (the four models, int8
  twins, ``weights.pt``), ``load_networks_from_checkpoint``;
- ``verify``: ``verify_export`` and its ``TOLERANCES`` (ONNX vs torch);
- ``quantize``: ``quantize_model`` (static QDQ int8), ``calibration_frames``,
  ``restore_identity_initializers``, ``INT8_BARS``;
- ``torch_bench``: ``TorchBackend``, the torch-eager twin of the runtime's ONNX
  backend, for ``effiscene bench``'s torch rows.

Command line: ``effiscene export --ckpt CKPT -o models/ [--int8]``.
"""
