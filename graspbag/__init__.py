"""graspbag: offline evaluation of multi-hypothesis grasp detection over robot recordings."""

__version__ = "0.1.0"
