"""Action tokenizers: turn action chunks into the discrete tokens a policy predicts."""
