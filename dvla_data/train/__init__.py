"""The compact trainer and evaluator (`dvla`)."""
