"""wasd-eval: closed-loop LIBERO evaluation of wasd decoding configurations (JSONL) and reports."""
__version__ = "0.1.0"
