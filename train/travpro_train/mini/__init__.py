"""The paper's pipeline in miniature: a procedural terrain dataset (dataset.py)."""
