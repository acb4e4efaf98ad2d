"""Rigs and cameras (under construction)."""
