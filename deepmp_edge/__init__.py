"""The torch-free edge runtime of deepmp-edge."""

__version__ = "0.1.0"

