"""effiscene.nn."""
