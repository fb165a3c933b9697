"""The committed model zoo, shipped as package data (read through importlib.resources)."""
