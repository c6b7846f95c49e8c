"""effiscene.metrics."""
