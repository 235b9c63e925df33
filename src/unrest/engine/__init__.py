"""What every stage runs on: one training loop, checkpoints, and the inference guard.

The engine imports no stage (data, models, uncertainty, ...): only the configuration and the
files module below it.
"""
