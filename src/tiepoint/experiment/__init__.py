"""The reconstruction experiment and the built-in synthetic survey."""
