"""effiscene.rfm."""
