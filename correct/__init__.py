"""Canonical tables → pose offsets, residuals, corrected programs (numpy only)."""
