"""ive: Imagine, Verify, Execute — VLM-guided, memory-driven exploration of tabletop scenes."""

__version__ = "0.1.0"
