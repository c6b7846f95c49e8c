"""effiscene.runtime."""
