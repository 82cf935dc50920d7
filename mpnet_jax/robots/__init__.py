"""Robots: placeholder."""
