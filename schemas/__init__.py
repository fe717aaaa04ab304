"""Versioned JSON Schema files of the MetaGrasp record types (data, not code)."""
