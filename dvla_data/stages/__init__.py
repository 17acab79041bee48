"""Pipeline stages: each a small object with one job, configured by a dataclass."""
