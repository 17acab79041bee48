"""dvla-data: datasets for multimodal chain-of-thought VLA policies, written as LeRobot datasets."""

__version__ = "0.1.0"
