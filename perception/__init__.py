"""Perception: the TCN tactile classifier, its data loaders and its Drake LeafSystem."""
