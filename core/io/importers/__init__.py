"""Importers that write scene directories from other datasets."""
