"""Shipped CLIDD weights (one state dict per variant) and their manifest."""
