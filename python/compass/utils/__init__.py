"""Small helpers: distributed training."""
