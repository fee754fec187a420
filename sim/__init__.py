"""Digital twin."""
