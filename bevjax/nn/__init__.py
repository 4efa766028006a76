"""Flax modules of BEVFormer: backbone, neck, attention, encoder, heads."""
