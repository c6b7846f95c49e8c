"""The ``effiscene`` command line (installed as ``effiscene.cli``)."""
