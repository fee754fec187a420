"""Surgical task executive."""
