"""The canonical training loop."""
