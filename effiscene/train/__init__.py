"""effiscene.train."""
