"""The map stage: structure from motion (pycolmap) and the map folder format."""
