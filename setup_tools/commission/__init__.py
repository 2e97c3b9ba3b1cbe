"""Commissioning: a bundle learns the cell's own look from frames of good parts taken in the cell."""
