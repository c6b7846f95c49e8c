"""effiscene.geometry."""
