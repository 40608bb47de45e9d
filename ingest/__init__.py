"""MCAP → canonical Arrow tables (mm, ns); the only package that imports mcap."""
