"""Shipped network weights (package data): seg_unet.pt + seg_unet.json, from surgex train seg."""
