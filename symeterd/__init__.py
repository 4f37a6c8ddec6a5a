"""Symeter: live silo compaction and volume from a packing tractor."""
__version__ = "0.1.0"
