"""Readers of raw demonstrations."""
