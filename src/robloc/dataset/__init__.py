"""Data sets: the on-disk format (one writer, one reader), generation presets, checks, import, the torch Dataset."""
