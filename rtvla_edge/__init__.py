"""rtvla-edge: take a distilled RT-VLA driving model from a PyTorch checkpoint to a car."""

__version__ = "0.1.0"
