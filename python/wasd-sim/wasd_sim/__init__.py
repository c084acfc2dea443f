"""wasd-sim: LIBERO environments, near-contact geometry, scripted experts, demonstration collection."""
__version__ = "0.1.0"
