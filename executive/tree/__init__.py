"""The tree language: spec models, units, loader, lint and schema."""
