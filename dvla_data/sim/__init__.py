"""Simulators: building the environments demos were recorded in, and replaying demos in them."""
