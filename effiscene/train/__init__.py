"""effiscene.train — the unsupervised three-stage trainer (torch).

- :mod:`.config`: the run configuration (``TrainConfig``), read from TOML on top of the
  stage defaults; ``ModelConfig`` declares each model key once (network, builder
  argument, allowed values), from which the networks, merges and checks follow;
- :mod:`.stages`: ``build_nets`` and ``StageModel`` — each stage's energy and
  ``StageModel.infer``, the inference chain validation scores;
- :mod:`.trainer`: the loop (logging, validation, checkpoints, resume, DDP via
  :mod:`.distributed`); :mod:`.dataset`: pairs, crops, augmentation;
  :mod:`.validate`: metrics on held-aside pairs;
- :mod:`.checkpoint`: the checkpoint format and ``load_nets_and_config``, the one way
  to build networks from a checkpoint; :mod:`.ckpt_tools`: average, merge, fork
  (``effiscene ckpt``).
"""
