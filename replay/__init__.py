"""Parquet / Arrow tables → rerun recordings; the only package that imports rerun."""
