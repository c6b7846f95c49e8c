"""effiscene.io."""
