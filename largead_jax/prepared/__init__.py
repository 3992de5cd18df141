"""The prepared dataset: the preparation command, its on-disk cache, feature statistics,
temporal segments and the data report."""
from .cache import CacheError, PreparedSource
from .prepare import dataset_dir, is_prepared, prepare

__all__ = ["CacheError", "PreparedSource", "dataset_dir", "is_prepared", "prepare"]
