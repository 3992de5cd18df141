"""Readers of the real datasets on disk, each yielding the `Frame` contract (see sources.py)."""
