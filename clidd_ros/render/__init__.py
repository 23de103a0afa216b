"""Exact ray-plane renderer used to make the ground-truth fixture bags."""
