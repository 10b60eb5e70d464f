"""Shipped, redistributable assets: the CC0 human template (and its loader) and the trained feature weights.
Data only; imports nothing from the package."""
