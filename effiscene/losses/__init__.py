"""effiscene.losses."""
