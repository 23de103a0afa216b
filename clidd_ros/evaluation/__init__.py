"""Accuracy evaluation: synthetic homographies, HPatches layout, real sequences."""
