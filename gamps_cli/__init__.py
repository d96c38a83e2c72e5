"""gamps: experiment runner and results database for Gradient-Aware Model-based Policy Search."""

__version__ = "0.1.0"
