"""Harnesses that run the reference implementation's own code side by side (``model_harness``)."""
