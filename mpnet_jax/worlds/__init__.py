"""Worlds: placeholder."""
