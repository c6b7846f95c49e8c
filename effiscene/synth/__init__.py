"""effiscene.synth."""
