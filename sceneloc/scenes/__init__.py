"""Scenes: the 7-Scenes reader and the synthetic room renderer."""
