"""Variants beyond the paper that are not part of the ``paper`` or ``cpu`` presets."""
